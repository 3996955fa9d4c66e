#include <fcntl.h>
#include <google/protobuf/util/json_util.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cctype>
#include <cerrno>
#include <cstdio>
#include <cstring>

#include "surfgrind/service/job.h"
#include "surfgrind/sim/error.h"

namespace surfgrind::service {
namespace {

// protobuf names fields in its messages by their proto names (degree_u); users write the JSON
// names (degreeU). Rewrite the identifiers inside the "(path)" prefix to the JSON spelling.
std::string ToJsonFieldNames(std::string msg) {
  const size_t open = msg.find('('), close = msg.find(')');
  if (open != 0 || close == std::string::npos) return msg;
  std::string out;
  for (size_t i = 0; i < msg.size(); ++i) {
    if (i > open && i < close && msg[i] == '_' && i + 1 < close &&
        std::islower(static_cast<unsigned char>(msg[i + 1]))) {
      out += static_cast<char>(std::toupper(static_cast<unsigned char>(msg[++i])));
    } else {
      out += msg[i];
    }
  }
  return out;
}

std::string OneLine(std::string s) {
  for (char& c : s) {
    if (c == '\n' || c == '\r') c = ' ';
  }
  while (!s.empty() && (s.back() == ' ' || s.back() == '^')) s.pop_back();
  return s;
}

// A strict RFC 8259 syntax check, run before protobuf's parser: that one also takes trailing
// commas, single-quoted strings and unquoted keys, and a job file is a contract with the other
// tools that read and write it. It checks syntax only (protobuf checks the fields and values) and
// reports the first error with its line and column (1-based; columns count characters).
class StrictJsonCheck {
 public:
  struct Failure {
    size_t at;
    std::string what;
  };

  explicit StrictJsonCheck(std::string_view text) : t_(text) {}

  // Throws Failure at the first syntax error.
  void Run() {
    SkipSpace();
    if (i_ == t_.size()) Fail(i_, "the file is empty, expected a JSON object");
    Value(0);
    SkipSpace();
    if (i_ != t_.size()) Fail(i_, Found() + " after the end of the JSON value");
  }

  // Line and column of a byte offset: "3:14".
  std::string Position(size_t at) const {
    size_t line = 1, col = 1;
    for (size_t k = 0; k < at && k < t_.size(); ++k) {
      const auto c = static_cast<unsigned char>(t_[k]);
      if (c == '\n') {
        ++line;
        col = 1;
      } else if ((c & 0xC0) != 0x80) {  // not a UTF-8 continuation byte
        ++col;
      }
    }
    return std::to_string(line) + ":" + std::to_string(col);
  }

 private:
  static constexpr int kMaxDepth = 200;

  [[noreturn]] void Fail(size_t at, std::string what) { throw Failure{at, std::move(what)}; }

  // What is at the cursor, for messages: "'x'", "byte 0x01", "the end of the file".
  std::string Found() const {
    if (i_ >= t_.size()) return "the end of the file";
    const auto c = static_cast<unsigned char>(t_[i_]);
    char buf[16];
    if (c > 0x20 && c < 0x7F) {
      std::snprintf(buf, sizeof buf, "'%c'", c);
    } else {
      std::snprintf(buf, sizeof buf, "byte 0x%02X", c);
    }
    return buf;
  }

  static bool IsWordChar(char c) {
    return std::isalnum(static_cast<unsigned char>(c)) || c == '_' || c == '$';
  }

  std::string_view Word() const {
    size_t end = i_;
    while (end < t_.size() && IsWordChar(t_[end])) ++end;
    return t_.substr(i_, end - i_);
  }

  void SkipSpace() {
    while (i_ < t_.size()) {
      const char c = t_[i_];
      if (c == ' ' || c == '\t' || c == '\n' || c == '\r') {
        ++i_;
      } else if (c == '/' && i_ + 1 < t_.size() && (t_[i_ + 1] == '/' || t_[i_ + 1] == '*')) {
        Fail(i_, "comments are not allowed in JSON");
      } else {
        return;
      }
    }
  }

  void Value(int depth) {
    if (depth > kMaxDepth) Fail(i_, "nested deeper than " + std::to_string(kMaxDepth) + " levels");
    if (i_ == t_.size()) Fail(i_, "unexpected end of the file, expected a value");
    const char c = t_[i_];
    if (c == '{') return Object(depth);
    if (c == '[') return Array(depth);
    if (c == '"') return String();
    if (c == '-' || (c >= '0' && c <= '9')) return Number();
    if (c == '\'') Fail(i_, "strings must use double quotes");
    if (c == '+') Fail(i_, "a number cannot start with '+'");
    if (c == '.') Fail(i_, "a number needs a digit before the decimal point");
    if (IsWordChar(c)) {
      const std::string_view w = Word();
      if (w == "true" || w == "false" || w == "null") {
        i_ += w.size();
        return;
      }
      if (w == "NaN" || w == "Infinity") {
        Fail(i_, std::string(w) + " is not a JSON value; write it as a string, \"" +
                     std::string(w) + "\"");
      }
      std::string what(1, '\'');
      what.append(w).append("' is not a JSON value (strings must use double quotes)");
      Fail(i_, what);
    }
    Fail(i_, "unexpected " + Found() + ", expected a value");
  }

  void Object(int depth) {
    const size_t open = i_++;
    SkipSpace();
    if (i_ < t_.size() && t_[i_] == '}') {
      ++i_;
      return;
    }
    for (;;) {
      if (i_ == t_.size()) {
        Fail(i_, "unexpected end of the file: the object opened at " + Position(open) +
                     " is not closed");
      }
      const char c = t_[i_];
      if (c == '\'') Fail(i_, "strings must use double quotes");
      if (c != '"') {
        if (IsWordChar(c)) Fail(i_, "object keys must be quoted strings");
        Fail(i_, "expected an object key in double quotes, found " + Found());
      }
      String();
      SkipSpace();
      if (i_ == t_.size() || t_[i_] != ':') {
        Fail(i_, "expected ':' after the object key, found " + Found());
      }
      ++i_;
      SkipSpace();
      Value(depth + 1);
      SkipSpace();
      if (i_ < t_.size() && t_[i_] == '}') {
        ++i_;
        return;
      }
      if (i_ == t_.size() || t_[i_] != ',') {
        if (i_ == t_.size()) {
          Fail(i_, "unexpected end of the file: the object opened at " + Position(open) +
                       " is not closed");
        }
        Fail(i_, "expected ',' or '}' after an object member, found " + Found());
      }
      const size_t comma = i_++;
      SkipSpace();
      if (i_ < t_.size() && t_[i_] == '}') Fail(comma, "trailing comma before '}'");
    }
  }

  void Array(int depth) {
    const size_t open = i_++;
    SkipSpace();
    if (i_ < t_.size() && t_[i_] == ']') {
      ++i_;
      return;
    }
    for (;;) {
      if (i_ < t_.size() && t_[i_] == ',') Fail(i_, "an array element is missing before ','");
      Value(depth + 1);
      SkipSpace();
      if (i_ < t_.size() && t_[i_] == ']') {
        ++i_;
        return;
      }
      if (i_ == t_.size()) {
        Fail(i_, "unexpected end of the file: the array opened at " + Position(open) +
                     " is not closed");
      }
      if (t_[i_] != ',') Fail(i_, "expected ',' or ']' after an array element, found " + Found());
      const size_t comma = i_++;
      SkipSpace();
      if (i_ < t_.size() && t_[i_] == ']') Fail(comma, "trailing comma before ']'");
    }
  }

  void String() {
    const size_t open = i_++;
    for (;;) {
      if (i_ == t_.size()) {
        Fail(open, "the string that starts here is not closed");
      }
      const auto c = static_cast<unsigned char>(t_[i_]);
      if (c == '"') {
        ++i_;
        return;
      }
      if (c < 0x20) {
        Fail(i_, c == '\n' ? "line break inside a string (the string that starts at " +
                                 Position(open) + " is not closed, or write it as \\n)"
                           : "control character " + Found() +
                                 " inside a string; write it as an escape (\\t, \\u0001)");
      }
      if (c == '\\') {
        ++i_;
        if (i_ == t_.size()) continue;  // reported as an unclosed string
        const char e = t_[i_];
        if (e == 'u') {
          for (int k = 1; k <= 4; ++k) {
            if (i_ + k >= t_.size() || !std::isxdigit(static_cast<unsigned char>(t_[i_ + k]))) {
              Fail(i_ - 1, "\\u must be followed by four hex digits");
            }
          }
          i_ += 4;
        } else if (std::strchr("\"\\/bfnrt", e) == nullptr || e == '\0') {
          char what[48];
          if (e > 0x20 && e < 0x7F) {
            std::snprintf(what, sizeof what, "invalid escape '\\%c' in a string", e);
          } else {
            std::snprintf(what, sizeof what, "invalid escape (a backslash before byte 0x%02X)",
                          static_cast<unsigned char>(e));
          }
          Fail(i_ - 1, what);
        }
      }
      ++i_;
    }
  }

  void Number() {
    const auto digit = [&] { return i_ < t_.size() && t_[i_] >= '0' && t_[i_] <= '9'; };
    if (t_[i_] == '-') {
      ++i_;
      if (Word() == "Infinity") Fail(i_ - 1, "-Infinity is not a JSON value; write \"-Infinity\"");
      if (!digit()) Fail(i_, "expected a digit after '-', found " + Found());
    }
    if (t_[i_] == '0') {
      ++i_;
      if (digit()) Fail(i_ - 1, "numbers cannot have leading zeros");
    } else {
      while (digit()) ++i_;
    }
    if (i_ < t_.size() && t_[i_] == '.') {
      ++i_;
      if (!digit()) Fail(i_, "expected a digit after the decimal point, found " + Found());
      while (digit()) ++i_;
    }
    if (i_ < t_.size() && (t_[i_] == 'e' || t_[i_] == 'E')) {
      ++i_;
      if (i_ < t_.size() && (t_[i_] == '+' || t_[i_] == '-')) ++i_;
      if (!digit()) Fail(i_, "expected a digit in the exponent, found " + Found());
      while (digit()) ++i_;
    }
  }

  std::string_view t_;
  size_t i_ = 0;
};

}  // namespace

namespace {

// A UTF-8 byte order mark, as some Windows editors write, is not part of the JSON text.
std::string_view WithoutBom(std::string_view json) {
  constexpr std::string_view kBom = "\xEF\xBB\xBF";
  if (json.substr(0, kBom.size()) == kBom) json.remove_prefix(kBom.size());
  return json;
}

void CheckStrict(std::string_view json, const std::string& source, const std::string& what) {
  StrictJsonCheck check(json);
  try {
    check.Run();
  } catch (const StrictJsonCheck::Failure& f) {
    ThrowInvalid(source + ":" + check.Position(f.at), "is not a valid " + what + ": " + f.what);
  }
}

}  // namespace

v1::Cell ParseCellJson(std::string_view json, const std::string& source) {
  json = WithoutBom(json);
  CheckStrict(json, source, "cell");  // on the text as written: its lines and columns
  // Parsed as a job's `cell`, so its errors carry the same field paths.
  return ParseJobJson("{\"cell\": " + std::string(json) + "\n}", source).cell();
}

v1::Job ParseJobJson(std::string_view json, const std::string& source) {
  json = WithoutBom(json);
  CheckStrict(json, source, "job");
  v1::Job job;
  google::protobuf::util::JsonParseOptions options;
  options.ignore_unknown_fields = false;  // a misspelt field is an error, never ignored
  const auto status = google::protobuf::util::JsonStringToMessage(
      google::protobuf::StringPiece(json.data(), json.size()), &job, options);
  if (!status.ok()) {
    ThrowInvalid(source,
                 "is not a valid job: " + ToJsonFieldNames(OneLine(std::string(status.message()))));
  }
  return job;
}

JobFile LoadJobFile(const std::filesystem::path& path) {
  JobFile f;
  const std::string text = ReadJobText(path);
  f.path = path;
  std::error_code ec;
  f.base_dir = std::filesystem::absolute(path, ec).parent_path();
  f.job = ParseJobJson(text, path.string());
  return f;
}

std::string ReadJobText(const std::filesystem::path& path) {
  // Only a file that does not exist is NOT_FOUND; one that exists but cannot be read (a folder,
  // no permission) is INVALID_ARGUMENT with the system's reason.
  const std::string name = path.string();
  const auto fail = [&](int err) {
    if (err == ENOENT || err == ENOTDIR) throw Error(ErrorCode::kNotFound, name, "no such file");
    if (err == EISDIR) ThrowInvalid(name, "is a directory, not a job file");
    ThrowInvalid(name, std::string("cannot be read: ") + std::strerror(err));
  };
  if (name.empty()) ThrowInvalid("job file", "empty path");
  const int fd = ::open(name.c_str(), O_RDONLY | O_CLOEXEC);
  if (fd < 0) fail(errno);
  std::string text;
  int err = 0;
  struct stat st {};
  if (::fstat(fd, &st) != 0) {
    err = errno;
  } else if (S_ISDIR(st.st_mode)) {
    err = EISDIR;
  } else {
    char buf[1 << 16];
    for (;;) {
      const ssize_t n = ::read(fd, buf, sizeof buf);
      if (n > 0) {
        text.append(buf, static_cast<size_t>(n));
      } else if (n == 0) {
        break;
      } else if (errno != EINTR) {
        err = errno;
        break;
      }
    }
  }
  ::close(fd);
  if (err != 0) fail(err);
  return text;
}

}  // namespace surfgrind::service
