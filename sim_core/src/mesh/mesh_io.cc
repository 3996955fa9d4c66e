// Stock-mesh readers (STL binary/ASCII, OBJ, PLY ascii/binary little/big endian) and writers.
//
// Each reader takes the whole file into memory and parses the buffer (std::from_chars for text, so
// there is no per-token iostream cost). Every count read from a file is checked against the bytes
// that are actually there before anything is reserved, every read is bounds-checked, and every
// error names the line (text formats) or the byte offset / element index (binary formats).
#include "surfgrind/sim/mesh/triangle_mesh.h"

#include <sys/mman.h>

#include <algorithm>
#include <array>
#include <bit>
#include <cerrno>
#include <charconv>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <limits>
#include <memory>
#include <new>
#include <optional>
#include <string>
#include <string_view>
#include <system_error>
#include <utility>
#include <vector>

#include <Eigen/Geometry>

#include "surfgrind/sim/error.h"

namespace surfgrind::sim {
namespace {

using Path = std::filesystem::path;
using Triangle = std::array<uint32_t, 3>;

// Vertex indices are uint32; the largest value is kept free as the welder's empty-slot marker.
constexpr uint64_t kMaxVertices = std::numeric_limits<uint32_t>::max();

[[noreturn]] void Invalid(const Path& path, const std::string& reason) {
  ThrowInvalid(path.string(), reason);
}

std::string AtLine(size_t line) { return "line " + std::to_string(line) + ": "; }

// A token for a message: quoted, at most 40 bytes, control and non-ASCII bytes as \xNN.
std::string Quote(std::string_view s) {
  constexpr size_t kMaxShown = 40;
  std::string out = "'";
  const size_t shown = std::min(s.size(), kMaxShown);
  for (size_t i = 0; i < shown; ++i) {
    const auto c = static_cast<unsigned char>(s[i]);
    if (c >= 0x20 && c < 0x7F) {
      out += static_cast<char>(c);
    } else {
      char hex[8];
      std::snprintf(hex, sizeof hex, "\\x%02X", c);
      out += hex;
    }
  }
  if (s.size() > shown) out += "...";
  out += "'";
  return out;
}

std::string FormatFloat(double v) {
  char buf[64];
  const auto result = std::to_chars(buf, buf + sizeof buf, v);
  return std::string(buf, result.ptr);
}

char AsciiLower(char c) { return (c >= 'A' && c <= 'Z') ? static_cast<char>(c - 'A' + 'a') : c; }

bool EqualsIgnoreCase(std::string_view a, std::string_view b) {
  if (a.size() != b.size()) return false;
  for (size_t i = 0; i < a.size(); ++i) {
    if (AsciiLower(a[i]) != AsciiLower(b[i])) return false;
  }
  return true;
}

bool IsSpace(char c) {
  return c == ' ' || c == '\t' || c == '\n' || c == '\r' || c == '\v' || c == '\f';
}

std::string_view StripUtf8Bom(std::string_view s) {
  if (s.size() >= 3 && s.substr(0, 3) == "\xEF\xBB\xBF") s.remove_prefix(3);
  return s;
}

// ---------------------------------------------------------------------------------------------
// Reading

// The bytes of a file, in a buffer that is neither zero-filled before the read nor (where the
// system takes the hint) faulted in 4 KiB page by page: a big file is read into huge pages.
class FileBytes {
 public:
  explicit FileBytes(const Path& path);
  std::string_view view() const { return {data_.get(), size_}; }

 private:
  struct Free {
    void operator()(char* p) const { std::free(p); }
  };
  using Buffer = std::unique_ptr<char, Free>;
  static Buffer Allocate(size_t size);

  Buffer data_;
  size_t size_ = 0;
};

FileBytes::Buffer FileBytes::Allocate(size_t size) {
  constexpr size_t kHugePage = size_t{2} << 20;
  char* p = nullptr;
  if (size >= kHugePage) {
    const size_t rounded = (size + kHugePage - 1) / kHugePage * kHugePage;
    p = static_cast<char*>(std::aligned_alloc(kHugePage, rounded));
#ifdef MADV_HUGEPAGE
    if (p != nullptr) ::madvise(p, rounded, MADV_HUGEPAGE);  // only a hint; failure is fine
#endif
  } else {
    p = static_cast<char*>(std::malloc(std::max<size_t>(size, 1)));
  }
  if (p == nullptr) throw std::bad_alloc();
  return Buffer(p);
}

FileBytes::FileBytes(const Path& path) {
  std::error_code ec;
  if (std::filesystem::is_directory(path, ec)) {
    throw Error(ErrorCode::kNotFound, path.string(), "cannot be opened: it is a directory");
  }
  std::FILE* file = std::fopen(path.c_str(), "rb");
  if (file == nullptr) {
    throw Error(ErrorCode::kNotFound, path.string(),
                std::string("cannot be opened: ") + std::strerror(errno));
  }
  struct Closer {
    std::FILE* file;
    ~Closer() { std::fclose(file); }
  } closer{file};

  const uintmax_t expected = std::filesystem::file_size(path, ec);
  if (!ec && expected > 0 && expected < std::numeric_limits<size_t>::max() / 2) {
    data_ = Allocate(static_cast<size_t>(expected));
    size_ = std::fread(data_.get(), 1, static_cast<size_t>(expected), file);
  }
  std::string more;  // whatever the size did not tell (a file that grew, a pipe)
  char chunk[1 << 16];
  for (size_t n; (n = std::fread(chunk, 1, sizeof chunk, file)) > 0;) more.append(chunk, n);
  if (std::ferror(file) != 0) {
    Invalid(path, std::string("cannot be read: ") + std::strerror(errno));
  }
  if (!more.empty()) {
    Buffer data = Allocate(size_ + more.size());
    if (size_ > 0) std::memcpy(data.get(), data_.get(), size_);
    std::memcpy(data.get() + size_, more.data(), more.size());
    data_ = std::move(data);
    size_ += more.size();
  }
}

// Unaligned load of a T stored with the given byte order.
template <typename T>
T Load(const unsigned char* p, bool big_endian) {
  unsigned char bytes[sizeof(T)];
  if (big_endian == (std::endian::native == std::endian::big)) {
    std::memcpy(bytes, p, sizeof(T));
  } else {
    for (size_t i = 0; i < sizeof(T); ++i) bytes[i] = p[sizeof(T) - 1 - i];
  }
  T value;
  std::memcpy(&value, bytes, sizeof(T));
  return value;
}

// Splits text into whitespace-separated tokens, counting lines.
class Tokenizer {
 public:
  explicit Tokenizer(std::string_view text, size_t first_line = 1)
      : text_(text), line_(first_line), token_line_(first_line) {}

  // The next token, or an empty view at the end of the text (line() then stays the last token's).
  std::string_view Next() {
    SkipSpace();
    if (pos_ >= text_.size()) return {};
    token_line_ = line_;
    const size_t start = pos_;
    while (pos_ < text_.size() && !IsSpace(text_[pos_])) ++pos_;
    return text_.substr(start, pos_ - start);
  }
  // Skips to the end of the current line (its '\n' is counted by the next Next()).
  void SkipRestOfLine() {
    while (pos_ < text_.size() && text_[pos_] != '\n') ++pos_;
  }
  bool AtEnd() {
    SkipSpace();
    return pos_ >= text_.size();
  }
  // The line of the token returned last.
  size_t line() const { return token_line_; }

 private:
  void SkipSpace() {
    while (pos_ < text_.size() && IsSpace(text_[pos_])) {
      if (text_[pos_] == '\n') ++line_;
      ++pos_;
    }
  }

  std::string_view text_;
  size_t pos_ = 0;
  size_t line_;
  size_t token_line_;
};

// Calls fn(line_number, line) for each line of text, the '\n' and a trailing '\r' removed.
template <typename Fn>
void ForEachLine(std::string_view text, Fn&& fn) {
  size_t line_number = 0;
  for (size_t pos = 0; pos < text.size();) {
    size_t eol = text.find('\n', pos);
    if (eol == std::string_view::npos) eol = text.size();
    std::string_view line = text.substr(pos, eol - pos);
    if (!line.empty() && line.back() == '\r') line.remove_suffix(1);
    fn(++line_number, line);
    pos = eol + 1;
  }
}

enum class NumberStatus { kOk, kBad, kOutOfRange };

// std::from_chars takes no leading '+', which files do contain; "+-1" stays invalid.
bool StripPlus(std::string_view* s) {
  if (s->empty() || s->front() != '+') return true;
  s->remove_prefix(1);
  return !s->empty() && s->front() != '+' && s->front() != '-';
}

// Parses a whole token as a float or double ("nan" and "inf" included; the caller checks
// finiteness). Underflow gives the nearest value (zero or subnormal); overflow gives kOutOfRange.
template <typename T>
NumberStatus ParseReal(std::string_view s, T* out) {
  if (!StripPlus(&s) || s.empty()) return NumberStatus::kBad;
  const char* end = s.data() + s.size();
  const auto [ptr, ec] = std::from_chars(s.data(), end, *out);
  if (ptr != end) return NumberStatus::kBad;
  if (ec == std::errc()) return NumberStatus::kOk;
  if (ec != std::errc::result_out_of_range) return NumberStatus::kBad;
  // from_chars reports underflow and overflow alike; strtod tells them apart.
  const std::string copy(s);
  T value;
  if constexpr (std::is_same_v<T, float>) {
    value = std::strtof(copy.c_str(), nullptr);
  } else {
    value = std::strtod(copy.c_str(), nullptr);
  }
  if (std::isinf(value)) return NumberStatus::kOutOfRange;
  *out = value;
  return NumberStatus::kOk;
}

bool ParseInt(std::string_view s, int64_t* out) {
  if (!StripPlus(&s) || s.empty()) return false;
  const char* end = s.data() + s.size();
  const auto [ptr, ec] = std::from_chars(s.data(), end, *out);
  return ec == std::errc() && ptr == end;
}

bool ParseUint(std::string_view s, uint64_t* out) {
  if (!StripPlus(&s) || s.empty()) return false;
  const char* end = s.data() + s.size();
  const auto [ptr, ec] = std::from_chars(s.data(), end, *out);
  return ec == std::errc() && ptr == end;
}

// Merges exactly equal positions (compared by float bit pattern, -0 taken as +0) into one vertex,
// with an open-addressing hash table that holds the keys inline (one cache miss a lookup).
class VertexWelder {
 public:
  VertexWelder(const Path& path, std::vector<Eigen::Vector3f>* vertices, size_t expected)
      : path_(path), vertices_(vertices) {
    expected = std::min<size_t>(expected, size_t{1} << 26);
    size_t capacity = 64;
    while (capacity < expected * 2) capacity *= 2;
    slots_.assign(capacity, Slot{});
    vertices_->reserve(expected);
  }

  uint32_t Add(float x, float y, float z) {
    if ((size_ + 1) * 2 > slots_.size()) Grow();
    const uint32_t kx = Bits(x), ky = Bits(y), kz = Bits(z);
    const size_t mask = slots_.size() - 1;
    size_t i = Hash(kx, ky, kz) & mask;
    for (; slots_[i].index != kEmpty; i = (i + 1) & mask) {
      const Slot& slot = slots_[i];
      if (slot.x == kx && slot.y == ky && slot.z == kz) return slot.index;
    }
    if (size_ >= kMaxVertices) {
      Invalid(path_, "has more than " + std::to_string(kMaxVertices) + " distinct vertices");
    }
    const auto index = static_cast<uint32_t>(size_++);
    slots_[i] = Slot{kx, ky, kz, index};
    vertices_->emplace_back(x, y, z);
    return index;
  }

 private:
  static constexpr uint32_t kEmpty = std::numeric_limits<uint32_t>::max();
  struct Slot {
    uint32_t x = 0, y = 0, z = 0;
    uint32_t index = kEmpty;
  };

  static uint32_t Bits(float f) {
    if (f == 0.0f) f = 0.0f;  // -0 and +0 are the same position
    return std::bit_cast<uint32_t>(f);
  }
  static uint64_t Hash(uint32_t x, uint32_t y, uint32_t z) {
    uint64_t h = ((uint64_t{x} << 32) | y) * 0x9E3779B97F4A7C15ull;
    h ^= (uint64_t{z} + 0x632BE59BD9B4E019ull) * 0xC2B2AE3D27D4EB4Full;
    h ^= h >> 31;
    h *= 0xBF58476D1CE4E5B9ull;
    h ^= h >> 29;
    return h;
  }
  void Grow() {
    std::vector<Slot> slots(slots_.size() * 2);
    const size_t mask = slots.size() - 1;
    for (const Slot& slot : slots_) {
      if (slot.index == kEmpty) continue;
      size_t i = Hash(slot.x, slot.y, slot.z) & mask;
      while (slots[i].index != kEmpty) i = (i + 1) & mask;
      slots[i] = slot;
    }
    slots_ = std::move(slots);
  }

  const Path& path_;
  std::vector<Eigen::Vector3f>* vertices_;
  std::vector<Slot> slots_;
  size_t size_ = 0;
};

bool IsDegenerate(const TriangleMesh& mesh, const Triangle& t) {
  if (t[0] == t[1] || t[1] == t[2] || t[0] == t[2]) return true;
  const Eigen::Vector3d a = mesh.vertices_mm[t[0]].cast<double>();
  const Eigen::Vector3d n =
      (mesh.vertices_mm[t[1]].cast<double>() - a).cross(mesh.vertices_mm[t[2]].cast<double>() - a);
  return n.x() == 0.0 && n.y() == 0.0 && n.z() == 0.0;
}

// Drops the zero-area triangles of a mesh whose indices are all in range and whose vertices are
// all finite; throws if none is left.
TriangleMesh Finish(const Path& path, TriangleMesh mesh, MeshLoadStats* stats) {
  const size_t total = mesh.triangles.size();
  size_t kept = 0;
  for (size_t i = 0; i < total; ++i) {
    if (!IsDegenerate(mesh, mesh.triangles[i])) mesh.triangles[kept++] = mesh.triangles[i];
  }
  mesh.triangles.resize(kept);
  if (stats != nullptr) stats->dropped_degenerate = total - kept;
  if (kept == 0) {
    Invalid(path, "holds no non-degenerate triangle (all " + std::to_string(total) +
                      " triangles have zero area)");
  }
  return mesh;
}

// Fans a polygon (v0 v1 v2 ... vn) into triangles (v0 vi vi+1).
void AddFan(const std::vector<uint32_t>& corners, std::vector<Triangle>* triangles) {
  for (size_t i = 1; i + 1 < corners.size(); ++i) {
    triangles->push_back({corners[0], corners[i], corners[i + 1]});
  }
}

// --- STL -------------------------------------------------------------------------------------

constexpr size_t kStlHeaderBytes = 84;  // 80-byte header + uint32 triangle count
constexpr size_t kStlTriangleBytes = 50;

// Whether the text begins (after a BOM and whitespace) with the keyword "solid".
bool StartsWithSolid(std::string_view data) {
  data = StripUtf8Bom(data);
  size_t i = 0;
  while (i < data.size() && IsSpace(data[i])) ++i;
  data.remove_prefix(i);
  return data.size() >= 5 && EqualsIgnoreCase(data.substr(0, 5), "solid") &&
         (data.size() == 5 || IsSpace(data[5]));
}

// Whether the data holds control bytes that no text file has (float data almost always does).
bool HasBinaryBytes(std::string_view data) {
  return std::any_of(data.begin(), data.end(), [](char ch) {
    const auto c = static_cast<unsigned char>(ch);
    return (c < 0x20 && !IsSpace(ch)) || c == 0x7F;
  });
}

TriangleMesh ParseBinaryStl(const Path& path, std::string_view data, uint32_t count) {
  TriangleMesh mesh;
  mesh.triangles.reserve(count);  // the caller checked count against the file size
  VertexWelder welder(path, &mesh.vertices_mm, count / 2 + 16);
  const auto* bytes = reinterpret_cast<const unsigned char*>(data.data());
  for (uint32_t t = 0; t < count; ++t) {
    const size_t record = kStlHeaderBytes + size_t{t} * kStlTriangleBytes;
    Triangle triangle;
    for (int k = 0; k < 3; ++k) {
      float xyz[3];
      for (int j = 0; j < 3; ++j) {
        const size_t offset = record + 12 + 12 * k + 4 * j;  // past the 12-byte normal
        xyz[j] = Load<float>(bytes + offset, /*big_endian=*/false);
        if (!std::isfinite(xyz[j])) {
          Invalid(path, "triangle " + std::to_string(t) + " has a non-finite vertex coordinate (" +
                            FormatFloat(xyz[j]) + " at byte offset " + std::to_string(offset) +
                            ")");
        }
      }
      triangle[k] = welder.Add(xyz[0], xyz[1], xyz[2]);
    }
    mesh.triangles.push_back(triangle);
  }
  return mesh;
}

class AsciiStlParser {
 public:
  AsciiStlParser(const Path& path, std::string_view text)
      : path_(path), tok_(text), text_size_(text.size()) {}

  TriangleMesh Parse() {
    TriangleMesh mesh;
    VertexWelder welder(path_, &mesh.vertices_mm, text_size_ / 256 + 16);  // ~250 bytes a facet
    bool first = true;
    while (!tok_.AtEnd()) {
      std::string_view word = tok_.Next();
      if (!EqualsIgnoreCase(word, "solid")) {
        Fail(std::string(first ? "expected 'solid' at the start of an ASCII STL, found "
                               : "expected 'solid' after 'endsolid', found ") +
             Quote(word));
      }
      first = false;
      const size_t solid_line = tok_.line();
      tok_.SkipRestOfLine();  // the solid's name
      for (;;) {
        word = tok_.Next();
        if (word.empty()) {
          Fail("the file ends inside the solid begun on line " + std::to_string(solid_line) +
               " (no 'endsolid')");
        }
        if (EqualsIgnoreCase(word, "endsolid")) {
          tok_.SkipRestOfLine();  // the solid's name
          break;
        }
        if (!EqualsIgnoreCase(word, "facet")) {
          Fail("expected 'facet' or 'endsolid', found " + Quote(word));
        }
        Expect("normal");
        for (int j = 0; j < 3; ++j) ReadNumber(/*is_normal=*/true);  // ignored, may be nan
        Expect("outer");
        Expect("loop");
        Triangle triangle;
        for (int k = 0; k < 3; ++k) {
          Expect("vertex");
          const float x = ReadNumber(false);
          const float y = ReadNumber(false);
          const float z = ReadNumber(false);
          triangle[k] = welder.Add(x, y, z);
        }
        Expect("endloop");
        Expect("endfacet");
        mesh.triangles.push_back(triangle);
      }
    }
    if (mesh.triangles.empty()) Invalid(path_, "the ASCII STL holds no facets");
    return mesh;
  }

 private:
  [[noreturn]] void Fail(const std::string& what) const {
    Invalid(path_, AtLine(tok_.line()) + what);
  }

  void Expect(std::string_view keyword) {
    const std::string_view word = tok_.Next();
    if (!EqualsIgnoreCase(word, keyword)) {
      Fail("expected '" + std::string(keyword) + "', found " +
           (word.empty() ? std::string("the end of the file") : Quote(word)));
    }
  }

  float ReadNumber(bool is_normal) {
    const std::string_view word = tok_.Next();
    const char* what = is_normal ? "facet normal component" : "vertex coordinate";
    if (word.empty()) Fail(std::string("expected a ") + what + ", found the end of the file");
    float value = 0.0f;
    switch (ParseReal(word, &value)) {
      case NumberStatus::kOk:
        break;
      case NumberStatus::kBad:
        Fail("bad number " + Quote(word) + " for a " + what);
      case NumberStatus::kOutOfRange:
        if (is_normal) return 0.0f;
        Fail("vertex coordinate " + Quote(word) + " is outside the float range");
    }
    if (!is_normal && !std::isfinite(value)) {
      Fail("vertex has a non-finite coordinate " + Quote(word));
    }
    return value;
  }

  const Path& path_;
  Tokenizer tok_;
  size_t text_size_;
};

TriangleMesh ReadStl(const Path& path, std::string_view data) {
  if (data.size() >= kStlHeaderBytes) {
    const auto* bytes = reinterpret_cast<const unsigned char*>(data.data());
    const uint32_t count = Load<uint32_t>(bytes + 80, /*big_endian=*/false);
    const uint64_t expected = kStlHeaderBytes + uint64_t{count} * kStlTriangleBytes;
    if (expected == data.size()) {
      if (count == 0) Invalid(path, "the binary STL header says it holds 0 triangles");
      return ParseBinaryStl(path, data, count);
    }
    const std::string sizes = "header says " + std::to_string(count) + " triangles (" +
                              std::to_string(expected) + " bytes) but the file has " +
                              std::to_string(data.size()) + " bytes";
    // Not a binary STL of the size its header says. Text that starts with "solid" is ASCII;
    // anything else is reported as the binary STL it most likely is.
    const bool solid = StartsWithSolid(data);
    const bool binary_bytes = HasBinaryBytes(data);
    if (!solid && !binary_bytes) {
      Invalid(path, "is neither a binary STL (" + sizes +
                        ") nor an ASCII STL (it does not start with 'solid')");
    }
    if (binary_bytes) {
      const char* what = data.size() < expected ? "truncated" : "longer than its header says";
      Invalid(path, std::string("binary STL is ") + what + ": " + sizes);
    }
  } else if (!StartsWithSolid(data)) {
    Invalid(path, "is neither a binary STL (" + std::to_string(data.size()) +
                      " bytes, shorter than the 84-byte header) nor an ASCII STL (it does not "
                      "start with 'solid')");
  }
  return AsciiStlParser(path, StripUtf8Bom(data)).Parse();
}

// --- OBJ -------------------------------------------------------------------------------------

TriangleMesh ReadObj(const Path& path, std::string_view data) {
  TriangleMesh mesh;
  std::vector<uint32_t> corners;
  // Positive indices may point forward; they are checked once the vertex count is known. Kept:
  // each line whose index exceeds every earlier forward index, so the first bad line is found.
  std::vector<std::pair<uint64_t, size_t>> forward_refs;  // (1-based index, line)
  size_t faces = 0;

  ForEachLine(StripUtf8Bom(data), [&](size_t line_number, std::string_view line) {
    if (const size_t hash = line.find('#'); hash != std::string_view::npos) {
      line = line.substr(0, hash);
    }
    Tokenizer tok(line);
    const std::string_view keyword = tok.Next();
    auto fail = [&](const std::string& what) { Invalid(path, AtLine(line_number) + what); };

    if (keyword == "v") {
      float xyz[3] = {0.0f, 0.0f, 0.0f};
      int numbers = 0;
      for (std::string_view word = tok.Next(); !word.empty(); word = tok.Next(), ++numbers) {
        float value;
        const NumberStatus status = ParseReal(word, &value);
        if (status == NumberStatus::kBad) fail("bad number " + Quote(word) + " in a 'v' record");
        if (numbers >= 3) continue;  // w, or a vertex colour
        if (status == NumberStatus::kOutOfRange) {
          fail("vertex coordinate " + Quote(word) + " is outside the float range");
        }
        if (!std::isfinite(value)) {
          fail("vertex " + std::to_string(mesh.vertices_mm.size() + 1) +
               " has a non-finite coordinate " + Quote(word));
        }
        xyz[numbers] = value;
      }
      if (numbers < 3 || numbers > 7) {
        fail("a 'v' record needs 3 to 7 numbers (x y z, then w or a colour), found " +
             std::to_string(numbers));
      }
      if (mesh.vertices_mm.size() >= kMaxVertices) {
        fail("more than " + std::to_string(kMaxVertices) + " vertices");
      }
      mesh.vertices_mm.emplace_back(xyz[0], xyz[1], xyz[2]);
    } else if (keyword == "f") {
      corners.clear();
      const uint64_t defined = mesh.vertices_mm.size();
      for (std::string_view word = tok.Next(); !word.empty(); word = tok.Next()) {
        // i, i/t, i//n or i/t/n; only i is used, t and n must be integers or (n's t) empty.
        const size_t slash = word.find('/');
        int64_t index = 0;
        bool ok = ParseInt(word.substr(0, slash), &index);
        if (ok && slash != std::string_view::npos) {
          const std::string_view rest = word.substr(slash + 1);
          const size_t slash2 = rest.find('/');
          int64_t unused = 0;
          const std::string_view t = rest.substr(0, slash2);
          if (slash2 == std::string_view::npos) {
            ok = ParseInt(t, &unused);
          } else {
            ok = (t.empty() || ParseInt(t, &unused)) && ParseInt(rest.substr(slash2 + 1), &unused);
          }
        }
        if (!ok) fail("bad face vertex " + Quote(word) + " (expected i, i/t, i//n or i/t/n)");
        if (index == 0) fail("face index 0 is invalid (OBJ indices start at 1)");
        if (index > 0) {
          if (static_cast<uint64_t>(index) > kMaxVertices) {
            fail("face index " + std::to_string(index) + " is out of range");
          }
          if (static_cast<uint64_t>(index) > defined &&
              (forward_refs.empty() || static_cast<uint64_t>(index) > forward_refs.back().first)) {
            forward_refs.emplace_back(index, line_number);
          }
          corners.push_back(static_cast<uint32_t>(index - 1));
        } else {
          if (static_cast<uint64_t>(-(index + 1)) >= defined) {  // -(index+1): no overflow
            fail("relative face index " + std::to_string(index) +
                 " points before the first vertex (" + std::to_string(defined) +
                 " vertices so far)");
          }
          corners.push_back(static_cast<uint32_t>(static_cast<int64_t>(defined) + index));
        }
      }
      if (corners.size() < 3) {
        fail("a face has " + std::to_string(corners.size()) + " vertices, at least 3 needed");
      }
      AddFan(corners, &mesh.triangles);
      ++faces;
    }
    // Everything else (vn, vt, vp, o, g, s, usemtl, mtllib, l, p, ...) is not geometry we use.
  });

  const uint64_t count = mesh.vertices_mm.size();
  for (const auto& [index, line_number] : forward_refs) {
    if (index > count) {
      Invalid(path, AtLine(line_number) + "face index " + std::to_string(index) +
                        " out of range (the file has " + std::to_string(count) + " vertices)");
    }
  }
  if (faces == 0) {
    if (count == 0) Invalid(path, "holds no vertices and no faces");
    Invalid(path, "has " + std::to_string(count) + " vertices but no faces");
  }
  return mesh;
}

// --- PLY -------------------------------------------------------------------------------------

enum class PlyType : uint8_t {
  kInt8,
  kUint8,
  kInt16,
  kUint16,
  kInt32,
  kUint32,
  kFloat32,
  kFloat64
};

std::optional<PlyType> ParsePlyType(std::string_view name) {
  static constexpr std::pair<std::string_view, PlyType> kNames[] = {
      {"char", PlyType::kInt8},       {"int8", PlyType::kInt8},       {"uchar", PlyType::kUint8},
      {"uint8", PlyType::kUint8},     {"short", PlyType::kInt16},     {"int16", PlyType::kInt16},
      {"ushort", PlyType::kUint16},   {"uint16", PlyType::kUint16},   {"int", PlyType::kInt32},
      {"int32", PlyType::kInt32},     {"uint", PlyType::kUint32},     {"uint32", PlyType::kUint32},
      {"float", PlyType::kFloat32},   {"float32", PlyType::kFloat32}, {"double", PlyType::kFloat64},
      {"float64", PlyType::kFloat64},
  };
  for (const auto& [n, type] : kNames) {
    if (n == name) return type;
  }
  return std::nullopt;
}

const char* PlyTypeName(PlyType type) {
  switch (type) {
    case PlyType::kInt8:
      return "char";
    case PlyType::kUint8:
      return "uchar";
    case PlyType::kInt16:
      return "short";
    case PlyType::kUint16:
      return "ushort";
    case PlyType::kInt32:
      return "int";
    case PlyType::kUint32:
      return "uint";
    case PlyType::kFloat32:
      return "float";
    case PlyType::kFloat64:
      return "double";
  }
  return "?";
}

size_t PlyTypeSize(PlyType type) {
  switch (type) {
    case PlyType::kInt8:
    case PlyType::kUint8:
      return 1;
    case PlyType::kInt16:
    case PlyType::kUint16:
      return 2;
    case PlyType::kInt32:
    case PlyType::kUint32:
    case PlyType::kFloat32:
      return 4;
    case PlyType::kFloat64:
      return 8;
  }
  return 1;
}

bool IsIntegerType(PlyType type) { return type != PlyType::kFloat32 && type != PlyType::kFloat64; }

std::pair<int64_t, int64_t> IntegerRange(PlyType type) {
  switch (type) {
    case PlyType::kInt8:
      return {INT8_MIN, INT8_MAX};
    case PlyType::kUint8:
      return {0, UINT8_MAX};
    case PlyType::kInt16:
      return {INT16_MIN, INT16_MAX};
    case PlyType::kUint16:
      return {0, UINT16_MAX};
    case PlyType::kInt32:
      return {INT32_MIN, INT32_MAX};
    case PlyType::kUint32:
      return {0, UINT32_MAX};
    case PlyType::kFloat32:
    case PlyType::kFloat64:
      break;
  }
  return {0, 0};
}

enum class PlyRole : uint8_t { kSkip, kX, kY, kZ, kIndices };

struct PlyProperty {
  std::string name;
  PlyType type = PlyType::kFloat32;  // the item type for a list
  bool is_list = false;
  PlyType count_type = PlyType::kUint8;
  PlyRole role = PlyRole::kSkip;
  size_t line = 0;
};

struct PlyElement {
  std::string name;
  uint64_t count = 0;
  std::vector<PlyProperty> properties;
  size_t line = 0;
};

enum class PlyFormat { kAscii, kBinaryLittleEndian, kBinaryBigEndian };

struct PlyHeader {
  PlyFormat format = PlyFormat::kAscii;
  std::vector<PlyElement> elements;
  size_t data_offset = 0;  // the first byte after "end_header\n"
  size_t data_line = 0;    // the line that starts there
};

PlyHeader ParsePlyHeader(const Path& path, std::string_view data) {
  PlyHeader header;
  size_t pos = 0;
  size_t line_number = 0;
  auto next_line = [&](std::string_view* line) {
    if (pos >= data.size()) return false;
    size_t eol = data.find('\n', pos);
    if (eol == std::string_view::npos) eol = data.size();
    *line = data.substr(pos, eol - pos);
    while (!line->empty() && IsSpace(line->back())) line->remove_suffix(1);
    pos = std::min(eol + 1, data.size());
    ++line_number;
    return true;
  };
  auto fail = [&](const std::string& what) { Invalid(path, AtLine(line_number) + what); };

  std::string_view line;
  if (!next_line(&line) || line != "ply") {
    Invalid(path, "does not start with the PLY magic line 'ply'");
  }
  bool have_format = false;
  bool ended = false;
  while (!ended && next_line(&line)) {
    Tokenizer tok(line);
    const std::string_view keyword = tok.Next();
    if (keyword.empty() || keyword == "comment" || keyword == "obj_info") continue;
    if (keyword == "end_header") {
      if (!tok.AtEnd()) fail("unexpected text after 'end_header'");
      ended = true;
    } else if (keyword == "format") {
      if (have_format) fail("a second 'format' line");
      const std::string_view name = tok.Next();
      const std::string_view version = tok.Next();
      if (name == "ascii") {
        header.format = PlyFormat::kAscii;
      } else if (name == "binary_little_endian") {
        header.format = PlyFormat::kBinaryLittleEndian;
      } else if (name == "binary_big_endian") {
        header.format = PlyFormat::kBinaryBigEndian;
      } else {
        fail("unknown PLY format " + Quote(name) +
             " (expected ascii, binary_little_endian or binary_big_endian)");
      }
      if (version != "1.0") fail("unsupported PLY version " + Quote(version) + " (expected 1.0)");
      if (!tok.AtEnd()) fail("unexpected text after the format version");
      have_format = true;
    } else if (keyword == "element") {
      if (!have_format) fail("an 'element' line before the 'format' line");
      PlyElement element;
      element.name = std::string(tok.Next());
      const std::string_view count = tok.Next();
      if (element.name.empty()) fail("an 'element' line without a name");
      if (!ParseUint(count, &element.count)) {
        fail("element " + Quote(element.name) + " has a bad count " + Quote(count));
      }
      if (!tok.AtEnd()) fail("unexpected text after the element count");
      for (const PlyElement& other : header.elements) {
        if (other.name == element.name) {
          fail("a second element " + Quote(element.name) + " (the first is on line " +
               std::to_string(other.line) + ")");
        }
      }
      element.line = line_number;
      header.elements.push_back(std::move(element));
    } else if (keyword == "property") {
      if (header.elements.empty()) fail("a 'property' line before any 'element' line");
      PlyProperty property;
      property.line = line_number;
      std::string_view type = tok.Next();
      if (type == "list") {
        property.is_list = true;
        const std::string_view count_type = tok.Next();
        const std::optional<PlyType> ct = ParsePlyType(count_type);
        if (!ct) fail("unknown list count type " + Quote(count_type));
        if (!IsIntegerType(*ct)) fail("list count type " + Quote(count_type) + " is not integer");
        property.count_type = *ct;
        type = tok.Next();
      }
      const std::optional<PlyType> t = ParsePlyType(type);
      if (!t) fail("unknown property type " + Quote(type));
      property.type = *t;
      property.name = std::string(tok.Next());
      if (property.name.empty()) fail("a 'property' line without a name");
      if (!tok.AtEnd()) fail("unexpected text after the property name");
      header.elements.back().properties.push_back(std::move(property));
    } else {
      fail("unknown PLY header keyword " + Quote(keyword));
    }
  }
  if (!ended) Invalid(path, "the PLY header has no 'end_header' line");
  if (!have_format) Invalid(path, "the PLY header has no 'format' line");
  header.data_offset = pos;
  header.data_line = line_number + 1;
  return header;
}

// Where a value being read belongs, for messages.
struct PlyItem {
  const PlyElement* element = nullptr;
  uint64_t index = 0;
  const PlyProperty* property = nullptr;

  std::string Describe() const {
    return "element " + Quote(element->name) + " item " + std::to_string(index) + ", property " +
           Quote(property->name);
  }
};

class PlyBinarySource {
 public:
  PlyBinarySource(const Path& path, std::string_view data, size_t offset, bool big_endian)
      : path_(path),
        bytes_(reinterpret_cast<const unsigned char*>(data.data())),
        size_(data.size()),
        pos_(offset),
        big_endian_(big_endian) {}

  std::string Where() const { return "byte offset " + std::to_string(value_offset_) + ": "; }

  double ReadReal(PlyType type, const PlyItem& item) {
    const unsigned char* p = Take(1, type, item);
    switch (type) {
      case PlyType::kInt8:
        return static_cast<int8_t>(*p);
      case PlyType::kUint8:
        return *p;
      case PlyType::kInt16:
        return Load<int16_t>(p, big_endian_);
      case PlyType::kUint16:
        return Load<uint16_t>(p, big_endian_);
      case PlyType::kInt32:
        return Load<int32_t>(p, big_endian_);
      case PlyType::kUint32:
        return Load<uint32_t>(p, big_endian_);
      case PlyType::kFloat32:
        return Load<float>(p, big_endian_);
      case PlyType::kFloat64:
        return Load<double>(p, big_endian_);
    }
    return 0.0;
  }

  // `type` is an integer type (the header parser made sure).
  int64_t ReadInt(PlyType type, const PlyItem& item) {
    const unsigned char* p = Take(1, type, item);
    switch (type) {
      case PlyType::kInt8:
        return static_cast<int8_t>(*p);
      case PlyType::kUint8:
        return *p;
      case PlyType::kInt16:
        return Load<int16_t>(p, big_endian_);
      case PlyType::kUint16:
        return Load<uint16_t>(p, big_endian_);
      case PlyType::kInt32:
        return Load<int32_t>(p, big_endian_);
      case PlyType::kUint32:
        return Load<uint32_t>(p, big_endian_);
      case PlyType::kFloat32:
      case PlyType::kFloat64:
        break;
    }
    return 0;
  }

  void Skip(PlyType type, uint64_t count, const PlyItem& item) { Take(count, type, item); }

  void Finish() const {
    if (pos_ != size_) {
      Invalid(path_, "binary PLY has " + std::to_string(size_ - pos_) +
                         " bytes after the last element (from byte offset " + std::to_string(pos_) +
                         "); the header does not describe the data");
    }
  }

 private:
  const unsigned char* Take(uint64_t count, PlyType type, const PlyItem& item) {
    const uint64_t left = size_ - pos_;
    const size_t size = PlyTypeSize(type);
    if (count > left / size) {
      Invalid(path_, "binary PLY data is truncated at byte offset " + std::to_string(pos_) + ": " +
                         item.Describe() + " needs " + std::to_string(count) + " x " +
                         std::to_string(size) + " bytes but the file has " + std::to_string(size_) +
                         " bytes");
    }
    value_offset_ = pos_;
    const unsigned char* p = bytes_ + pos_;
    pos_ += static_cast<size_t>(count * size);
    return p;
  }

  const Path& path_;
  const unsigned char* bytes_;
  size_t size_;
  size_t pos_;
  size_t value_offset_ = 0;
  bool big_endian_;
};

class PlyAsciiSource {
 public:
  PlyAsciiSource(const Path& path, std::string_view data, size_t offset, size_t first_line)
      : path_(path), tok_(data.substr(offset), first_line) {}

  std::string Where() const { return AtLine(tok_.line()); }

  double ReadReal(PlyType type, const PlyItem& item) {
    if (IsIntegerType(type)) return static_cast<double>(ReadInt(type, item));
    const std::string_view word = Take(item);
    double value = 0.0;
    switch (ParseReal(word, &value)) {
      case NumberStatus::kOk:
        break;
      case NumberStatus::kBad:
        Fail("bad number " + Quote(word) + " for " + item.Describe());
      case NumberStatus::kOutOfRange:
        Fail(Quote(word) + " is outside the double range (" + item.Describe() + ")");
    }
    return value;
  }

  int64_t ReadInt(PlyType type, const PlyItem& item) {
    const std::string_view word = Take(item);
    int64_t value = 0;
    if (!ParseInt(word, &value)) {
      Fail("bad integer " + Quote(word) + " for " + item.Describe() + " (of type " +
           PlyTypeName(type) + ")");
    }
    const auto [lo, hi] = IntegerRange(type);
    if (value < lo || value > hi) {
      Fail(std::to_string(value) + " is out of range for " + PlyTypeName(type) + " (" +
           item.Describe() + ")");
    }
    return value;
  }

  void Skip(PlyType type, uint64_t count, const PlyItem& item) {
    // Each value is a token, so a hostile count ends at the end of the text.
    for (uint64_t i = 0; i < count; ++i) ReadReal(type, item);
  }

  void Finish() {
    if (!tok_.AtEnd()) {
      const std::string_view word = tok_.Next();
      Fail("unexpected data " + Quote(word) + " after the last element");
    }
  }

 private:
  [[noreturn]] void Fail(const std::string& what) const { Invalid(path_, Where() + what); }

  std::string_view Take(const PlyItem& item) {
    const std::string_view word = tok_.Next();
    if (word.empty()) Fail("the data ends early: " + item.Describe() + " is missing");
    return word;
  }

  const Path& path_;
  Tokenizer tok_;
};

template <typename Source>
void ReadPlyData(const Path& path, const PlyHeader& header, uint64_t vertex_count, Source* source,
                 TriangleMesh* mesh) {
  std::vector<uint32_t> corners;
  for (const PlyElement& element : header.elements) {
    if (element.properties.empty()) continue;
    const bool is_vertex = element.name == "vertex";
    PlyItem item{&element, 0, nullptr};
    for (uint64_t i = 0; i < element.count; ++i) {
      item.index = i;
      double xyz[3] = {0.0, 0.0, 0.0};
      for (const PlyProperty& property : element.properties) {
        item.property = &property;
        if (!property.is_list) {
          if (property.role == PlyRole::kSkip) {
            source->Skip(property.type, 1, item);
            continue;
          }
          const int axis = static_cast<int>(property.role) - static_cast<int>(PlyRole::kX);
          const double value = source->ReadReal(property.type, item);
          if (!std::isfinite(value)) {
            Invalid(path, source->Where() + "vertex " + std::to_string(i) +
                              " has a non-finite coordinate (" + property.name + " = " +
                              FormatFloat(value) + ")");
          }
          if (std::abs(value) > std::numeric_limits<float>::max()) {
            Invalid(path, source->Where() + "vertex " + std::to_string(i) + " has coordinate " +
                              property.name + " = " + FormatFloat(value) +
                              ", outside the float range");
          }
          xyz[axis] = value;
          continue;
        }
        const int64_t count = source->ReadInt(property.count_type, item);
        if (count < 0) {
          Invalid(path, source->Where() + item.Describe() + " has a negative list count " +
                            std::to_string(count));
        }
        if (property.role != PlyRole::kIndices) {
          source->Skip(property.type, static_cast<uint64_t>(count), item);
          continue;
        }
        if (count < 3) {
          Invalid(path, source->Where() + "face " + std::to_string(i) + " has " +
                            std::to_string(count) + " vertex indices, at least 3 needed");
        }
        corners.clear();
        for (int64_t k = 0; k < count; ++k) {
          const int64_t index = source->ReadInt(property.type, item);
          if (index < 0 || static_cast<uint64_t>(index) >= vertex_count) {
            Invalid(path, source->Where() + "face " + std::to_string(i) + " has vertex index " +
                              std::to_string(index) + " out of range (the file has " +
                              std::to_string(vertex_count) + " vertices)");
          }
          corners.push_back(static_cast<uint32_t>(index));
        }
        AddFan(corners, &mesh->triangles);
      }
      if (is_vertex) {
        mesh->vertices_mm.emplace_back(static_cast<float>(xyz[0]), static_cast<float>(xyz[1]),
                                       static_cast<float>(xyz[2]));
      }
    }
  }
  source->Finish();
}

TriangleMesh ReadPly(const Path& path, std::string_view data) {
  PlyHeader header = ParsePlyHeader(path, data);

  PlyElement* vertex = nullptr;
  PlyElement* face = nullptr;
  for (PlyElement& element : header.elements) {
    if (element.name == "vertex") vertex = &element;
    if (element.name == "face") face = &element;
  }
  if (vertex == nullptr) Invalid(path, "the PLY header declares no 'vertex' element");
  if (vertex->count > kMaxVertices) {
    Invalid(path, AtLine(vertex->line) + "element 'vertex' has " + std::to_string(vertex->count) +
                      " items, more than the " + std::to_string(kMaxVertices) + " supported");
  }
  const char* axes[3] = {"x", "y", "z"};
  for (int axis = 0; axis < 3; ++axis) {
    PlyProperty* found = nullptr;
    for (PlyProperty& property : vertex->properties) {
      if (property.name == axes[axis]) {
        found = &property;
        break;
      }
    }
    if (found == nullptr) {
      Invalid(path, AtLine(vertex->line) + "element 'vertex' has no property '" + axes[axis] + "'");
    }
    if (found->is_list) {
      Invalid(path, AtLine(found->line) + "vertex property '" + axes[axis] + "' is a list");
    }
    found->role = static_cast<PlyRole>(static_cast<int>(PlyRole::kX) + axis);
  }
  if (face == nullptr) {
    Invalid(path, "has " + std::to_string(vertex->count) +
                      " vertices but no faces (the PLY header declares no 'face' element)");
  }
  PlyProperty* indices = nullptr;
  for (PlyProperty& property : face->properties) {
    if (property.name == "vertex_indices" || property.name == "vertex_index") {
      indices = &property;
      break;
    }
  }
  if (indices == nullptr) {
    Invalid(path, AtLine(face->line) +
                      "element 'face' has no property 'vertex_indices' or 'vertex_index'");
  }
  if (!indices->is_list) {
    Invalid(path,
            AtLine(indices->line) + "face property " + Quote(indices->name) + " is not a list");
  }
  if (!IsIntegerType(indices->type)) {
    Invalid(path, AtLine(indices->line) + "face property " + Quote(indices->name) +
                      " has non-integer items (" + PlyTypeName(indices->type) + ")");
  }
  indices->role = PlyRole::kIndices;

  // Check the declared counts against the bytes there before reserving anything.
  const uint64_t available = data.size() - header.data_offset;
  const bool binary = header.format != PlyFormat::kAscii;
  uint64_t needed = 0;  // a lower bound on the data size
  for (const PlyElement& element : header.elements) {
    uint64_t per_item = 0;
    for (const PlyProperty& property : element.properties) {
      // Binary: a scalar or a list count. ASCII: a value and a separator.
      per_item += binary ? PlyTypeSize(property.is_list ? property.count_type : property.type) : 2;
    }
    if (per_item == 0) continue;
    const uint64_t budget = available + (binary ? 0 : 1) - std::min(needed, available);
    if (element.count > budget / per_item) {
      Invalid(path, std::string(binary ? "binary" : "ASCII") +
                        " PLY data is truncated: " + "element " + Quote(element.name) +
                        " declares " + std::to_string(element.count) + " items of at least " +
                        std::to_string(per_item) + " bytes each, but only " +
                        std::to_string(available - std::min(needed, available)) + " of the " +
                        std::to_string(available) + " bytes after the header are left for it");
    }
    needed += element.count * per_item;
  }

  TriangleMesh mesh;
  mesh.vertices_mm.reserve(vertex->count);
  mesh.triangles.reserve(face->count);
  if (binary) {
    PlyBinarySource source(path, data, header.data_offset,
                           header.format == PlyFormat::kBinaryBigEndian);
    ReadPlyData(path, header, vertex->count, &source, &mesh);
  } else {
    PlyAsciiSource source(path, data, header.data_offset, header.data_line);
    ReadPlyData(path, header, vertex->count, &source, &mesh);
  }
  if (mesh.triangles.empty()) {
    if (vertex->count == 0) Invalid(path, "holds no vertices and no faces");
    Invalid(path, "has " + std::to_string(vertex->count) + " vertices but no faces");
  }
  return mesh;
}

// ---------------------------------------------------------------------------------------------
// Writing

// A buffered output file; a file left unfinished (an exception on the way) is removed.
class OutputFile {
 public:
  explicit OutputFile(const Path& path) : path_(path), file_(std::fopen(path.c_str(), "wb")) {
    if (file_ == nullptr) {
      throw Error(ErrorCode::kInvalidArgument, path.string(),
                  std::string("cannot be written: ") + std::strerror(errno));
    }
    buffer_.reserve(kChunk + 1024);
  }
  OutputFile(const OutputFile&) = delete;
  OutputFile& operator=(const OutputFile&) = delete;
  ~OutputFile() {
    if (file_ != nullptr) {
      std::fclose(file_);
      std::error_code ignored;
      std::filesystem::remove(path_, ignored);
    }
  }

  void Append(std::string_view text) {
    buffer_.append(text);
    if (buffer_.size() >= kChunk) Flush();
  }
  void Append(float value) {
    char buf[32];
    const auto result = std::to_chars(buf, buf + sizeof buf, value);  // shortest round trip
    Append(std::string_view(buf, static_cast<size_t>(result.ptr - buf)));
  }
  void Append(uint64_t value) {
    char buf[32];
    const auto result = std::to_chars(buf, buf + sizeof buf, value);
    Append(std::string_view(buf, static_cast<size_t>(result.ptr - buf)));
  }
  template <typename T>
  void AppendLittleEndian(T value) {
    unsigned char bytes[sizeof(T)];
    std::memcpy(bytes, &value, sizeof(T));
    if constexpr (std::endian::native == std::endian::big) std::reverse(bytes, bytes + sizeof(T));
    Append(std::string_view(reinterpret_cast<const char*>(bytes), sizeof(T)));
  }

  void Close() {
    Flush();
    std::FILE* file = std::exchange(file_, nullptr);
    if (std::fclose(file) != 0) {
      const int err = errno;
      std::error_code ignored;
      std::filesystem::remove(path_, ignored);
      throw Error(ErrorCode::kInvalidArgument, path_.string(),
                  std::string("write failed: ") + std::strerror(err));
    }
  }

 private:
  static constexpr size_t kChunk = size_t{1} << 20;

  void Flush() {
    if (!buffer_.empty() &&
        std::fwrite(buffer_.data(), 1, buffer_.size(), file_) != buffer_.size()) {
      throw Error(ErrorCode::kInvalidArgument, path_.string(),
                  std::string("write failed: ") + std::strerror(errno));
    }
    buffer_.clear();
  }

  const Path& path_;
  std::FILE* file_;
  std::string buffer_;
};

// Writers accept any coordinates (a test may want a file with a NaN) but not broken indices.
void CheckIndices(const Path& path, const TriangleMesh& mesh) {
  const size_t n = mesh.vertices_mm.size();
  for (size_t t = 0; t < mesh.triangles.size(); ++t) {
    for (const uint32_t index : mesh.triangles[t]) {
      if (index >= n) {
        Invalid(path, "cannot be written: triangle " + std::to_string(t) + " has vertex index " +
                          std::to_string(index) + " out of range (the mesh has " +
                          std::to_string(n) + " vertices)");
      }
    }
  }
}

Eigen::Vector3f UnitNormal(const TriangleMesh& mesh, const Triangle& t) {
  const Eigen::Vector3d a = mesh.vertices_mm[t[0]].cast<double>();
  const Eigen::Vector3d n =
      (mesh.vertices_mm[t[1]].cast<double>() - a).cross(mesh.vertices_mm[t[2]].cast<double>() - a);
  const double length = n.norm();
  if (!(length > 0.0) || !std::isfinite(length)) return Eigen::Vector3f::Zero();
  return (n / length).cast<float>();
}

}  // namespace

TriangleMesh LoadMesh(const std::filesystem::path& path, MeshLoadStats* stats) {
  if (stats != nullptr) *stats = MeshLoadStats{};
  std::string extension = path.extension().string();
  std::transform(extension.begin(), extension.end(), extension.begin(), AsciiLower);
  if (extension != ".stl" && extension != ".obj" && extension != ".ply") {
    Invalid(path, (extension.empty() ? std::string("has no file extension")
                                     : "has the unknown extension " + Quote(extension)) +
                      "; accepted mesh formats are .stl, .obj and .ply (case-insensitive)");
  }
  const FileBytes bytes(path);
  const std::string_view data = bytes.view();
  if (data.empty()) Invalid(path, "the file is empty");
  TriangleMesh mesh;
  if (extension == ".stl") {
    mesh = ReadStl(path, data);
  } else if (extension == ".obj") {
    mesh = ReadObj(path, data);
  } else {
    mesh = ReadPly(path, data);
  }
  return Finish(path, std::move(mesh), stats);
}

void WriteStlBinary(const std::filesystem::path& path, const TriangleMesh& mesh) {
  CheckIndices(path, mesh);
  if (mesh.triangles.size() > std::numeric_limits<uint32_t>::max()) {
    Invalid(path, "cannot be written: " + std::to_string(mesh.triangles.size()) +
                      " triangles do not fit a binary STL's uint32 count");
  }
  OutputFile out(path);
  char header[80] = {};
  constexpr std::string_view kTitle = "surfgrind binary STL";  // must not start with "solid"
  std::memcpy(header, kTitle.data(), kTitle.size());
  out.Append(std::string_view(header, sizeof header));
  out.AppendLittleEndian(static_cast<uint32_t>(mesh.triangles.size()));
  for (const Triangle& t : mesh.triangles) {
    const Eigen::Vector3f normal = UnitNormal(mesh, t);
    for (int j = 0; j < 3; ++j) out.AppendLittleEndian(normal[j]);
    for (const uint32_t index : t) {
      for (int j = 0; j < 3; ++j) out.AppendLittleEndian(mesh.vertices_mm[index][j]);
    }
    out.AppendLittleEndian(uint16_t{0});
  }
  out.Close();
}

void WriteStlAscii(const std::filesystem::path& path, const TriangleMesh& mesh) {
  CheckIndices(path, mesh);
  OutputFile out(path);
  out.Append("solid surfgrind\n");
  for (const Triangle& t : mesh.triangles) {
    const Eigen::Vector3f normal = UnitNormal(mesh, t);
    out.Append("  facet normal ");
    for (int j = 0; j < 3; ++j) {
      out.Append(normal[j]);
      out.Append(j < 2 ? " " : "\n    outer loop\n");
    }
    for (const uint32_t index : t) {
      out.Append("      vertex ");
      for (int j = 0; j < 3; ++j) {
        out.Append(mesh.vertices_mm[index][j]);
        out.Append(j < 2 ? " " : "\n");
      }
    }
    out.Append("    endloop\n  endfacet\n");
  }
  out.Append("endsolid surfgrind\n");
  out.Close();
}

void WriteObj(const std::filesystem::path& path, const TriangleMesh& mesh) {
  CheckIndices(path, mesh);
  OutputFile out(path);
  out.Append("# surfgrind mesh: ");
  out.Append(uint64_t{mesh.vertices_mm.size()});
  out.Append(" vertices, ");
  out.Append(uint64_t{mesh.triangles.size()});
  out.Append(" triangles\n");
  for (const Eigen::Vector3f& v : mesh.vertices_mm) {
    out.Append("v ");
    for (int j = 0; j < 3; ++j) {
      out.Append(v[j]);
      out.Append(j < 2 ? " " : "\n");
    }
  }
  for (const Triangle& t : mesh.triangles) {
    out.Append("f ");
    for (int j = 0; j < 3; ++j) {
      out.Append(uint64_t{t[j]} + 1);
      out.Append(j < 2 ? " " : "\n");
    }
  }
  out.Close();
}

void WritePlyBinary(const std::filesystem::path& path, const TriangleMesh& mesh) {
  CheckIndices(path, mesh);
  if (mesh.vertices_mm.size() > static_cast<size_t>(std::numeric_limits<int32_t>::max())) {
    Invalid(path, "cannot be written: " + std::to_string(mesh.vertices_mm.size()) +
                      " vertices do not fit the PLY file's int vertex indices");
  }
  OutputFile out(path);
  out.Append("ply\nformat binary_little_endian 1.0\ncomment surfgrind mesh\nelement vertex ");
  out.Append(uint64_t{mesh.vertices_mm.size()});
  out.Append("\nproperty float x\nproperty float y\nproperty float z\nelement face ");
  out.Append(uint64_t{mesh.triangles.size()});
  out.Append("\nproperty list uchar int vertex_indices\nend_header\n");
  for (const Eigen::Vector3f& v : mesh.vertices_mm) {
    for (int j = 0; j < 3; ++j) out.AppendLittleEndian(v[j]);
  }
  for (const Triangle& t : mesh.triangles) {
    out.AppendLittleEndian(uint8_t{3});
    for (const uint32_t index : t) out.AppendLittleEndian(static_cast<int32_t>(index));
  }
  out.Close();
}

}  // namespace surfgrind::sim
