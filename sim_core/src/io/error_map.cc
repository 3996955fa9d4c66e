// The error map: a software splat renderer (no display, no GPU) and a tiny embedded bitmap font,
// encoded to PNG in memory with libpng and written through AtomicFile.
//
// Layout (for the default 1280 x 800): a header line with the surfel count and the tolerance
// band; the part in the left 75 %, fitted with a margin, with a scale bar and the view direction
// under it; on the right the colour bar (its three segments min..lower, lower..upper, upper..max
// each get at least a fifth of its height, so a narrow band stays readable), tick labels in mm at
// min, lower, upper, max (and 0 inside the band), and a legend of the class shares.
#include "surfgrind/sim/io/error_map.h"

#include <png.h>
#include <tbb/blocked_range.h>
#include <tbb/parallel_for.h>
#include <tbb/parallel_reduce.h>
#include <tbb/task_arena.h>

#include <Eigen/Eigenvalues>
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <cstdio>
#include <functional>
#include <limits>
#include <string>
#include <string_view>
#include <vector>

#include "surfgrind/sim/error.h"
#include "surfgrind/sim/io/atomic_file.h"
#include "surfgrind/sim/io/error_colors.h"

namespace surfgrind::sim {
namespace {

// --- Bitmap font ---------------------------------------------------------------------------------

// Glyphs are 5 x 9 cells: rows 0-6 hold capitals, digits and the x-height (rows 2-6), rows 7-8
// the descenders. Drawn at an integer scale with one blank column between glyphs.
constexpr int kGlyphW = 5;
constexpr int kGlyphH = 9;
constexpr int kGlyphAdvance = kGlyphW + 1;
constexpr int kCapHeight = 7;
constexpr int kLineAdvance = kGlyphH + 2;

// Blocks of glyphs side by side: a line naming the glyphs, then kGlyphH rows of art in which
// glyph k takes columns [6k, 6k + 5), '#' set and '.' clear, one space between glyphs. Parsed at
// compile time; the static_assert below rejects a malformed table.
constexpr std::string_view kFontArt = R"(
0123456789.,-+%
.###. ..#.. .###. ##### ...#. ##### ..##. ##### .###. .###. ..... ..... ..... ..... ##...
#...# .##.. #...# ...#. ..##. #.... .#... ....# #...# #...# ..... ..... ..... ..#.. ##..#
#..## ..#.. ....# ..#.. .#.#. ####. #.... ...#. #...# #...# ..... ..... ..... ..#.. ...#.
#.#.# ..#.. ...#. ...#. #..#. ....# ####. ..#.. .###. .#### ..... ..... ##### ##### ..#..
##..# ..#.. ..#.. ....# ##### ....# #...# .#... #...# ....# ..... ..... ..... ..#.. .#...
#...# ..#.. .#... #...# ...#. #...# #...# .#... #...# ...#. .##.. .##.. ..... ..#.. #..##
.###. .###. ##### .###. ...#. .###. .###. .#... .###. .##.. .##.. .##.. ..... ..... ...##
..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..#.. ..... ..... .....
..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... .#... ..... ..... .....

[]():=/_?!<>;'"
.###. .###. ...#. .#... ..... ..... ..... ..... .###. ..#.. ...#. .#... ..... ..#.. .#.#.
.#... ...#. ..#.. ..#.. .##.. ..... ....# ..... #...# ..#.. ..#.. ..#.. .##.. ..#.. .#.#.
.#... ...#. .#... ...#. .##.. ##### ...#. ..... ....# ..#.. .#... ...#. .##.. .#... .#.#.
.#... ...#. .#... ...#. ..... ..... ..#.. ..... ...#. ..#.. #.... ....# ..... ..... .....
.#... ...#. .#... ...#. .##.. ##### .#... ..... ..#.. ..#.. .#... ...#. .##.. ..... .....
.#... ...#. ..#.. ..#.. .##.. ..... #.... ..... ..... ..... ..#.. ..#.. .##.. ..... .....
.###. .###. ...#. .#... ..... ..... ..... ..... ..#.. ..#.. ...#. .#... ..#.. ..... .....
..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... .#... ..... .....
..... ..... ..... ..... ..... ..... ..... ##### ..... ..... ..... ..... ..... ..... .....

*#|{}&ABCDEFGHI
..... .#.#. ..#.. ...## ##... .##.. .###. ####. .###. ###.. ##### ##### .###. #...# .###.
..#.. .#.#. ..#.. ..#.. ..#.. #..#. #...# #...# #...# #..#. #.... #.... #...# #...# ..#..
#.#.# ##### ..#.. ..#.. ..#.. #.#.. #...# #...# #.... #...# #.... #.... #.... #...# ..#..
.###. .#.#. ..#.. .#... ...#. .#... ##### ####. #.... #...# ####. ####. #.### ##### ..#..
#.#.# ##### ..#.. ..#.. ..#.. #.#.# #...# #...# #.... #...# #.... #.... #...# #...# ..#..
..#.. .#.#. ..#.. ..#.. ..#.. #..#. #...# #...# #...# #..#. #.... #.... #...# #...# ..#..
..... .#.#. ..#.. ...## ##... .##.# #...# ####. .###. ###.. ##### #.... .#### #...# .###.
..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... .....
..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... .....

JKLMNOPQRSTUVWX
..### #...# #.... #...# #...# .###. ####. .###. ####. .#### ##### #...# #...# #...# #...#
...#. #..#. #.... ##.## #...# #...# #...# #...# #...# #.... ..#.. #...# #...# #...# #...#
...#. #.#.. #.... #.#.# ##..# #...# #...# #...# #...# #.... ..#.. #...# #...# #...# .#.#.
...#. ##... #.... #.#.# #.#.# #...# ####. #...# ####. .###. ..#.. #...# #...# #.#.# ..#..
...#. #.#.. #.... #...# #..## #...# #.... #.#.# #.#.. ....# ..#.. #...# #...# #.#.# .#.#.
#..#. #..#. #.... #...# #...# #...# #.... #..#. #..#. ....# ..#.. #...# .#.#. #.#.# #...#
.##.. #...# ##### #...# #...# .###. #.... .##.# #...# ####. ..#.. .###. ..#.. .#.#. #...#
..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... .....
..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... ..... .....

YZabcdefghijklm
#...# ##### ..... #.... ..... ....# ..... ..##. ..... #.... ..#.. ...#. #.... .##.. .....
#...# ....# ..... #.... ..... ....# ..... .#..# ..... #.... ..... ..... #.... ..#.. .....
.#.#. ...#. .###. #.##. .###. .##.# .###. .#... .#### #.##. .##.. ..##. #..#. ..#.. ##.#.
..#.. ..#.. ....# ##..# #.... #..## #...# ###.. #...# ##..# ..#.. ...#. #.#.. ..#.. #.#.#
..#.. .#... .#### #...# #.... #...# ##### .#... #...# #...# ..#.. ...#. ##... ..#.. #.#.#
..#.. #.... #...# #...# #...# #...# #.... .#... #...# #...# ..#.. ...#. #.#.. ..#.. #.#.#
..#.. ##### .#### ####. .###. .#### .###. .#... .#### #...# .###. ...#. #..#. .###. #.#.#
..... ..... ..... ..... ..... ..... ..... ..... ....# ..... ..... #..#. ..... ..... .....
..... ..... ..... ..... ..... ..... ..... ..... .###. ..... ..... .##.. ..... ..... .....

nopqrstuvwxyz
..... ..... ..... ..... ..... ..... .#... ..... ..... ..... ..... ..... .....
..... ..... ..... ..... ..... ..... .#... ..... ..... ..... ..... ..... .....
#.##. .###. ####. .#### #.##. .#### ###.. #...# #...# #...# #...# #...# #####
##..# #...# #...# #...# ##..# #.... .#... #...# #...# #...# .#.#. #...# ...#.
#...# #...# #...# #...# #.... .###. .#... #...# #...# #.#.# ..#.. #...# ..#..
#...# #...# #...# #...# #.... ....# .#..# #..## .#.#. #.#.# .#.#. #...# .#...
#...# .###. ####. .#### #.... ####. ..##. .##.# ..#.. .#.#. #...# .#### #####
..... ..... #.... ....# ..... ..... ..... ..... ..... ..... ..... ....# .....
..... ..... #.... ....# ..... ..... ..... ..... ..... ..... ..... .###. .....
)";

struct Font {
  std::array<std::array<uint8_t, kGlyphH>, 128> rows{};  // bit 4 is the leftmost column
  std::array<bool, 128> defined{};
  bool ok = true;
};

constexpr Font ParseFont(std::string_view art) {
  Font font;
  size_t pos = 0;
  const auto next_line = [&](std::string_view& line) {
    if (pos >= art.size()) return false;
    size_t end = art.find('\n', pos);
    if (end == std::string_view::npos) end = art.size();
    line = art.substr(pos, end - pos);
    pos = end + 1;
    return true;
  };
  std::string_view chars;
  while (next_line(chars)) {
    if (chars.empty()) continue;
    for (const char c : chars) {
      const auto u = static_cast<unsigned char>(c);
      if (u >= 128 || font.defined[u]) font.ok = false;
      if (u < 128) font.defined[u] = true;
    }
    for (int r = 0; r < kGlyphH; ++r) {
      std::string_view row;
      if (!next_line(row) || row.size() != chars.size() * kGlyphAdvance - 1) {
        font.ok = false;
        return font;
      }
      for (size_t k = 0; k < chars.size(); ++k) {
        uint8_t bits = 0;
        for (int c = 0; c < kGlyphW; ++c) {
          const char p = row[k * kGlyphAdvance + c];
          if (p == '#') {
            bits = static_cast<uint8_t>(bits | (1 << (kGlyphW - 1 - c)));
          } else if (p != '.') {
            font.ok = false;
          }
        }
        const size_t gap = k * kGlyphAdvance + kGlyphW;
        if (gap < row.size() && row[gap] != ' ') font.ok = false;
        const auto u = static_cast<unsigned char>(chars[k]);
        if (u < 128) font.rows[u][r] = bits;
      }
    }
  }
  return font;
}

constexpr Font kFont = ParseFont(kFontArt);
static_assert(kFont.ok, "the font table is malformed");
static_assert(kFont.defined['?'], "unknown characters are drawn as '?'");

// --- Canvas --------------------------------------------------------------------------------------

constexpr Rgb kInk{40, 40, 40};
constexpr Rgb kFaintInk{110, 110, 110};

// An RGB canvas, white to begin with.
struct Canvas {
  Canvas(int width, int height)
      : w(width), h(height), rgb(static_cast<size_t>(width) * height * 3, 255) {}

  // Fills [x0, x1) x [y0, y1), clipped to the canvas.
  void FillRect(int x0, int y0, int x1, int y1, const Rgb& c) {
    x0 = std::max(x0, 0);
    y0 = std::max(y0, 0);
    x1 = std::min(x1, w);
    y1 = std::min(y1, h);
    for (int y = y0; y < y1; ++y) {
      uint8_t* p = &rgb[(static_cast<size_t>(y) * w + x0) * 3];
      for (int x = x0; x < x1; ++x, p += 3) {
        p[0] = c[0];
        p[1] = c[1];
        p[2] = c[2];
      }
    }
  }
  void Outline(int x0, int y0, int x1, int y1, const Rgb& c) {
    FillRect(x0, y0, x1, y0 + 1, c);
    FillRect(x0, y1 - 1, x1, y1, c);
    FillRect(x0, y0, x0 + 1, y1, c);
    FillRect(x1 - 1, y0, x1, y1, c);
  }

  int w, h;
  std::vector<uint8_t> rgb;  // row-major, top row first
};

int TextWidth(std::string_view text, int scale) {
  return text.empty() ? 0 : (static_cast<int>(text.size()) * kGlyphAdvance - 1) * scale;
}

// Draws `text` with its top-left corner (the top of the capitals) at (x, y).
void DrawText(Canvas& canvas, int x, int y, std::string_view text, const Rgb& color, int scale) {
  for (const char c : text) {
    auto u = static_cast<unsigned char>(c);
    if (u >= 128 || !kFont.defined[u]) u = (c == ' ') ? 0 : '?';
    if (u != 0) {
      for (int r = 0; r < kGlyphH; ++r) {
        const uint8_t bits = kFont.rows[u][r];
        for (int col = 0; col < kGlyphW; ++col) {
          if (bits & (1 << (kGlyphW - 1 - col))) {
            canvas.FillRect(x + col * scale, y + r * scale, x + (col + 1) * scale,
                            y + (r + 1) * scale, color);
          }
        }
      }
    }
    x += kGlyphAdvance * scale;
  }
}

// --- Numbers -------------------------------------------------------------------------------------

std::string Printf(const char* format, auto... args) {
  char buffer[128];
  const int n = std::snprintf(buffer, sizeof(buffer), format, args...);
  return std::string(buffer, static_cast<size_t>(std::clamp(n, 0, int{sizeof(buffer)} - 1)));
}

// A signed value with `decimals` decimals; values that round to zero print unsigned.
std::string FormatSigned(double v, int decimals) {
  if (!std::isfinite(v)) return "?";
  if (std::abs(v) < 0.5 * std::pow(10.0, -decimals)) return Printf("%.*f", decimals, 0.0);
  return Printf("%+.*f", decimals, v);
}

// Enough decimals for two significant digits of the smallest non-zero value, and for distinct
// values to print differently: -0.02, +0.02, +0.1 give "-0.020", "+0.020", "+0.100".
int ChooseDecimals(const std::vector<double>& values) {
  constexpr int kMaxDecimals = 6;
  int decimals = 1;
  for (const double v : values) {
    if (std::isfinite(v) && v != 0) {
      decimals = std::max(decimals, 1 - static_cast<int>(std::floor(std::log10(std::abs(v)))));
    }
  }
  decimals = std::min(decimals, kMaxDecimals);
  for (; decimals < kMaxDecimals; ++decimals) {
    bool distinct = true;
    for (size_t i = 0; i < values.size() && distinct; ++i) {
      for (size_t j = i + 1; j < values.size() && distinct; ++j) {
        distinct = values[i] == values[j] ||
                   FormatSigned(values[i], decimals) != FormatSigned(values[j], decimals);
      }
    }
    if (distinct) break;
  }
  return decimals;
}

// 1234567 -> "1,234,567".
std::string GroupThousands(uint64_t n) {
  std::string digits = std::to_string(n), out;
  for (size_t i = 0; i < digits.size(); ++i) {
    if (i != 0 && (digits.size() - i) % 3 == 0) out += ',';
    out += digits[i];
  }
  return out;
}

// --- Statistics and view -------------------------------------------------------------------------

// Surfels are processed in fixed chunks; the deterministic reduction splits them the same way on
// every run, so the sums (and the image) do not depend on the thread count or scheduling.
constexpr size_t kChunk = size_t{1} << 15;

struct Stats {
  double min_mm = std::numeric_limits<double>::infinity();  // over finite d
  double max_mm = -std::numeric_limits<double>::infinity();
  double area_mm2[4] = {0, 0, 0, 0};  // by ErrorClass
  uint64_t count[4] = {0, 0, 0, 0};
  // Displaced points with finite coordinates, relative to `origin` (one of them): count, sum and
  // sum of outer products, for the principal axes.
  uint64_t points = 0;
  Eigen::Vector3d origin = Eigen::Vector3d::Zero();
  Eigen::Vector3d sum = Eigen::Vector3d::Zero();
  Eigen::Matrix3d sum_outer = Eigen::Matrix3d::Zero();

  void Merge(const Stats& o) {
    min_mm = std::min(min_mm, o.min_mm);
    max_mm = std::max(max_mm, o.max_mm);
    for (int c = 0; c < 4; ++c) {
      area_mm2[c] += o.area_mm2[c];
      count[c] += o.count[c];
    }
    points += o.points;
    sum += o.sum;
    sum_outer += o.sum_outer;
  }
};

Stats GatherStats(const WorkpieceModel& model, const SurfelState& state,
                  const ToleranceBand& band) {
  const size_t n = model.size();
  Stats empty;
  for (size_t i = 0; i < n; ++i) {
    const Eigen::Vector3d q = state.DisplacedPoint(model, i).cast<double>();
    if (q.allFinite()) {
      empty.origin = q;
      break;
    }
  }
  const bool has_area = model.area_mm2.size() == n;
  return tbb::parallel_deterministic_reduce(
      tbb::blocked_range<size_t>(0, n, kChunk), empty,
      [&](const tbb::blocked_range<size_t>& range, Stats s) {
        for (size_t i = range.begin(); i != range.end(); ++i) {
          const float d = state.d_mm[i];
          const auto c = static_cast<int>(Classify(d, band));
          ++s.count[c];
          if (has_area && std::isfinite(model.area_mm2[i])) s.area_mm2[c] += model.area_mm2[i];
          if (std::isfinite(d)) {
            s.min_mm = std::min(s.min_mm, static_cast<double>(d));
            s.max_mm = std::max(s.max_mm, static_cast<double>(d));
          }
          const Eigen::Vector3d q = state.DisplacedPoint(model, i).cast<double>();
          if (!q.allFinite()) continue;
          const Eigen::Vector3d r = q - s.origin;
          ++s.points;
          s.sum += r;
          s.sum_outer.noalias() += r * r.transpose();
        }
        return s;
      },
      [](Stats a, const Stats& b) {
        a.Merge(b);
        return a;
      });
}

struct View {
  Eigen::Vector3f x, y;  // image right and image up
  Eigen::Vector3f w;     // toward the viewer: depth = p . w, larger is nearer
};

// The view looks at what was ground: if any surfel's displacement fell below its stock (d < d0),
// the view axis is the principal axis, from the side, that the ground surfels' design normals
// (area-weighted) face most, so a closed solid ground on one face is seen from that face, not
// from an untouched one. Otherwise the smallest principal axis of the displaced points, oriented
// toward the side that most design normals face. Image x is the largest remaining axis (its
// largest component made positive, so a plate along X reads left to right), and image
// y = w x x keeps the view unmirrored.
View ChooseView(const WorkpieceModel& model, const SurfelState& state, const Stats& s) {
  View view{Eigen::Vector3f::UnitX(), Eigen::Vector3f::UnitY(), Eigen::Vector3f::UnitZ()};
  if (s.points == 0) return view;
  const double n = static_cast<double>(s.points);
  const Eigen::Vector3d mean = s.sum / n;
  const Eigen::Matrix3d cov = s.sum_outer / n - mean * mean.transpose();
  const Eigen::SelfAdjointEigenSolver<Eigen::Matrix3d> solver(cov);
  if (solver.info() != Eigen::Success || !solver.eigenvectors().allFinite()) return view;
  const Eigen::Matrix3d axes = solver.eigenvectors();  // columns, ascending eigenvalues
  const bool has_area = model.area_mm2.size() == model.size();
  const Eigen::Vector3d ground = tbb::parallel_deterministic_reduce(
      tbb::blocked_range<size_t>(0, std::min(model.size(), state.d_mm.size()), kChunk),
      Eigen::Vector3d(Eigen::Vector3d::Zero()),
      [&](const tbb::blocked_range<size_t>& range, Eigen::Vector3d sum) {
        for (size_t i = range.begin(); i != range.end(); ++i) {
          const float d = state.d_mm[i], d0 = model.d0_mm.size() > i ? model.d0_mm[i] : NAN;
          if (!(d < d0 - 1e-6f)) continue;  // not ground (or no stock)
          const float a = has_area && model.area_mm2[i] > 0 ? model.area_mm2[i] : 1e-3f;
          sum += static_cast<double>(a) * model.n_W[i].cast<double>();
        }
        return sum;
      },
      std::plus<Eigen::Vector3d>());
  int view_axis = 0;
  double view_sign = 0;  // 0: not chosen by what was ground
  if (ground.norm() > 0) {
    double best = -1;
    for (int k = 0; k < 3; ++k) {
      const double along = axes.col(k).dot(ground);
      if (std::abs(along) > best) {
        best = std::abs(along);
        view_axis = k;
        view_sign = along >= 0 ? 1 : -1;
      }
    }
  }
  Eigen::Vector3d w = axes.col(view_axis);
  Eigen::Vector3d x = axes.col(view_axis == 2 ? 1 : 2);
  Eigen::Index largest = 0;
  x.cwiseAbs().maxCoeff(&largest);
  if (x[largest] < 0) x = -x;
  if (view_sign != 0) {
    view.x = x.cast<float>();
    view.w = (view_sign * w).cast<float>();
    view.y = (view_sign * w).cross(x).normalized().cast<float>();
    return view;
  }
  const Eigen::Vector3f wf = w.cast<float>();
  const int64_t facing = tbb::parallel_reduce(  // normals facing +w minus those facing -w
      tbb::blocked_range<size_t>(0, model.n_W.size(), kChunk), int64_t{0},
      [&](const tbb::blocked_range<size_t>& range, int64_t f) {
        for (size_t i = range.begin(); i != range.end(); ++i) {
          const float dot = model.n_W[i].dot(wf);
          f += (dot > 0) - (dot < 0);
        }
        return f;
      },
      std::plus<int64_t>());
  if (facing < 0) w = -w;
  view.x = x.cast<float>();
  view.w = w.cast<float>();
  view.y = w.cross(x).normalized().cast<float>();
  return view;
}

// --- Layout --------------------------------------------------------------------------------------

struct Rect {
  int x0 = 0, y0 = 0, x1 = 0, y1 = 0;  // [x0, x1) x [y0, y1)
  int width() const { return x1 - x0; }
  int height() const { return y1 - y0; }
};

struct Layout {
  explicit Layout(int w, int h) {
    scale = (w >= 800 && h >= 480) ? 2 : 1;
    line = kLineAdvance * scale;
    margin = 8 * scale;
    header_y = margin;
    const int panel_x = static_cast<int>(std::lround(0.75 * w));
    plot = {0, header_y + line + margin / 2, panel_x, h - line - margin};
    title = {panel_x + margin, plot.y0};
    const int legend_lines = 5;
    legend_y = h - margin - legend_lines * line;
    bar = {panel_x + margin + 2 * scale, title[1] + line + 2 * margin, 0, legend_y - 2 * line};
    bar.x1 = bar.x0 + 18 * scale;
    bar.y1 = std::max(bar.y1, bar.y0 + 2);
  }
  int scale, line, margin, header_y, legend_y;
  Rect plot, bar;
  std::array<int, 2> title;
};

// --- Splatting -----------------------------------------------------------------------------------

float Radius(const WorkpieceModel& model, size_t i) {
  if (model.radius_mm.size() != model.size()) return 0;
  const float r = model.radius_mm[i];
  return r > 0 && std::isfinite(r) ? r : 0.0f;
}

// Surfel i in view coordinates: u along view.x, v along view.y, depth along view.w.
Eigen::Vector3f ViewPoint(const WorkpieceModel& model, const SurfelState& state, const View& view,
                          size_t i) {
  const Eigen::Vector3f q = state.DisplacedPoint(model, i);
  return {q.dot(view.x), q.dot(view.y), q.dot(view.w)};
}

// The extent of the projected discs, overall and per run of kRun consecutive surfels (nearby ids
// are nearby in space, so a run covers a narrow strip of the image and the splatter can skip the
// runs that miss its rows). Nothing per surfel is stored: the projection is recomputed when
// splatting, which is cheaper than writing and reading back megabytes of fresh memory.
constexpr size_t kRun = 256;

struct Extent {
  float u_min = std::numeric_limits<float>::infinity(), u_max = -u_min;
  float v_min = u_min, v_max = -u_min;
  bool empty() const { return !(u_min <= u_max && v_min <= v_max); }
  void Merge(const Extent& o) {
    u_min = std::min(u_min, o.u_min);
    u_max = std::max(u_max, o.u_max);
    v_min = std::min(v_min, o.v_min);
    v_max = std::max(v_max, o.v_max);
  }
};

struct Projection {
  Extent all;
  std::vector<std::array<float, 2>> run_v;  // per run: min and max of v -+ r; +inf, -inf if none
};

Projection Project(const WorkpieceModel& model, const SurfelState& state, const View& view) {
  const size_t n = model.size(), runs = (n + kRun - 1) / kRun;
  Projection p;
  p.run_v.resize(runs);
  p.all = tbb::parallel_reduce(
      tbb::blocked_range<size_t>(0, runs, kChunk / kRun), Extent{},
      [&](const tbb::blocked_range<size_t>& range, Extent e) {
        for (size_t run = range.begin(); run != range.end(); ++run) {
          Extent re;
          for (size_t i = run * kRun; i < std::min(n, (run + 1) * kRun); ++i) {
            const Eigen::Vector3f uvz = ViewPoint(model, state, view, i);
            if (!uvz.allFinite()) continue;
            const float r = Radius(model, i);
            re.u_min = std::min(re.u_min, uvz.x() - r);
            re.u_max = std::max(re.u_max, uvz.x() + r);
            re.v_min = std::min(re.v_min, uvz.y() - r);
            re.v_max = std::max(re.v_max, uvz.y() + r);
          }
          p.run_v[run] = {re.v_min, re.v_max};
          e.Merge(re);
        }
        return e;
      },
      [](Extent a, const Extent& b) {
        a.Merge(b);
        return a;
      });
  return p;
}

// Maps view coordinates to canvas pixels: x = px0 + (u - u0) s, y = py0 + (v1 - v) s.
struct Fit {
  float scale_px_per_mm = 1;
  float u0 = 0, v1 = 0;    // the part's left (min u) and top (max v) edge, mm
  float px0 = 0, py0 = 0;  // where (u0, v1) lands on the canvas, px
};

// Fits the projected discs into `area` with `margin` pixels around, keeping the aspect ratio.
Fit FitPart(const Extent& e, const Rect& area, int margin) {
  Fit fit;
  if (e.empty()) return fit;
  const double avail_w = std::max(1, area.width() - 2 * margin);
  const double avail_h = std::max(1, area.height() - 2 * margin);
  const double ext_u = static_cast<double>(e.u_max) - e.u_min;
  const double ext_v = static_cast<double>(e.v_max) - e.v_min;
  double scale = std::numeric_limits<double>::infinity();
  if (ext_u > 0) scale = std::min(scale, avail_w / ext_u);
  if (ext_v > 0) scale = std::min(scale, avail_h / ext_v);
  if (!std::isfinite(scale) || !(scale > 0)) scale = 1;  // all points in one spot, no radius
  fit.scale_px_per_mm = static_cast<float>(scale);
  fit.u0 = e.u_min;
  fit.v1 = e.v_max;
  fit.px0 = static_cast<float>(area.x0 + 0.5 * (area.width() - ext_u * scale));
  fit.py0 = static_cast<float>(area.y0 + 0.5 * (area.height() - ext_v * scale));
  return fit;
}

// The smallest disc radius, px: more than half the pixel diagonal, so that a disc covers at least
// the pixel under its centre.
constexpr float kMinDiscPx = 0.75f;

// Each surfel is a disc of its radius facing the viewer at the depth of its centre; the nearest
// disc wins each pixel (ties: the lower id). The plot is cut into bands of rows drawn in
// parallel, each visiting the surfels whose run reaches its rows in id order: the image is the
// same for any number of threads.
void Splat(const WorkpieceModel& model, const SurfelState& state, const View& view,
           const Projection& p, const Fit& fit, const ColorScale& colors, const Rect& area,
           Canvas& canvas) {
  if (area.width() <= 0 || area.height() <= 0) return;
  const size_t n = model.size();
  const int threads = std::max(1, tbb::this_task_arena::max_concurrency());
  const int band_rows = std::max(8, (area.height() + 2 * threads - 1) / (2 * threads));
  const int bands = (area.height() + band_rows - 1) / band_rows;
  const float s = fit.scale_px_per_mm;
  const float xlo = static_cast<float>(area.x0), xhi = static_cast<float>(area.x1);
  const float ylo = static_cast<float>(area.y0), yhi = static_cast<float>(area.y1);
  const int zw = area.width();
  std::vector<float> depth(static_cast<size_t>(zw) * area.height(),
                           -std::numeric_limits<float>::infinity());
  const bool has_nd = state.n_WD.size() == n;
  const auto color_of = [&](size_t i) {
    float lit = std::abs((has_nd ? state.n_WD[i] : model.n_W[i]).dot(view.w));
    if (!std::isfinite(lit)) lit = std::abs(model.n_W[i].dot(view.w));
    if (!std::isfinite(lit)) lit = 1;
    const float f = 0.65f + 0.35f * std::min(lit, 1.0f);  // head-light Lambert, hues kept
    const Rgb c = ErrorColor(colors, state.d_mm[i]);
    return Rgb{static_cast<uint8_t>(c[0] * f + 0.5f), static_cast<uint8_t>(c[1] * f + 0.5f),
               static_cast<uint8_t>(c[2] * f + 0.5f)};
  };

  tbb::parallel_for(0, bands, [&](int band) {
    const int row0 = area.y0 + band * band_rows, row1 = std::min(area.y1, row0 + band_rows);
    const float top_row = std::max(static_cast<float>(row0), ylo);
    const float bottom_row = std::min(static_cast<float>(row1) - 1, yhi - 1);
    for (size_t run = 0; run < p.run_v.size(); ++run) {
      const auto [v_lo, v_hi] = p.run_v[run];
      if (!(fit.py0 + (fit.v1 - v_hi) * s - kMinDiscPx <= bottom_row + 1 &&
            fit.py0 + (fit.v1 - v_lo) * s + kMinDiscPx >= top_row)) {
        continue;  // no finite surfel, or none reaching this band
      }
      for (size_t i = run * kRun; i < std::min(n, (run + 1) * kRun); ++i) {
        const Eigen::Vector3f uvz = ViewPoint(model, state, view, i);
        const float cx = fit.px0 + (uvz.x() - fit.u0) * s;
        const float cy = fit.py0 + (fit.v1 - uvz.y()) * s;
        const float r = std::max(Radius(model, i) * s, kMinDiscPx), z = uvz.z();
        const float top = std::max(cy - r, top_row), bottom = std::min(cy + r, bottom_row);
        if (!(top <= bottom) || !(cx + r >= xlo && cx - r <= xhi) || !std::isfinite(z)) continue;
        Rgb c{};
        bool colored = false;  // colour only surfels that win a pixel
        const int j0 = static_cast<int>(top), j1 = static_cast<int>(bottom);
        for (int j = j0; j <= j1; ++j) {
          const float dy = static_cast<float>(j) + 0.5f - cy;
          const float rem = r * r - dy * dy;
          if (rem < 0) continue;
          const float half = std::sqrt(rem);
          const int i0 = static_cast<int>(std::ceil(std::max(cx - half - 0.5f, xlo)));
          const int i1 = static_cast<int>(std::floor(std::min(cx + half - 0.5f, xhi - 1)));
          float* zrow = &depth[static_cast<size_t>(j - area.y0) * zw] - area.x0;
          uint8_t* prow = &canvas.rgb[static_cast<size_t>(j) * canvas.w * 3];
          for (int x = i0; x <= i1; ++x) {
            if (z > zrow[x]) {
              if (!colored) {
                c = color_of(i);
                colored = true;
              }
              zrow[x] = z;
              prow[3 * x] = c[0];
              prow[3 * x + 1] = c[1];
              prow[3 * x + 2] = c[2];
            }
          }
        }
      }
    }
  });
}

// --- Overlays ------------------------------------------------------------------------------------

// 1, 2 or 5 times a power of ten, at most `limit`.
double NiceLength(double limit) {
  const double p = std::pow(10.0, std::floor(std::log10(limit)));
  for (const double m : {5.0, 2.0}) {
    if (m * p <= limit) return m * p;
  }
  return p;
}

void DrawScaleBarAndView(Canvas& canvas, const Layout& layout, const Fit& fit, const View& view) {
  const int s = layout.scale;
  const int x0 = layout.plot.x0 + layout.margin;
  const int y = layout.plot.y1 + layout.line / 2;
  const double target_mm = 0.15 * layout.plot.width() / fit.scale_px_per_mm;
  std::string label = "view from ";
  int x = x0;
  if (std::isfinite(target_mm) && target_mm > 0) {
    const double mm = NiceLength(target_mm);
    const int len = std::max(1, static_cast<int>(std::lround(mm * fit.scale_px_per_mm)));
    canvas.FillRect(x, y - s, x + len, y + s, kInk);
    canvas.FillRect(x, y - 4 * s, x + s, y + 4 * s, kInk);
    canvas.FillRect(x + len - s, y - 4 * s, x + len, y + 4 * s, kInk);
    x += len + 4 * s;
    const std::string text = Printf("%g mm", mm);
    DrawText(canvas, x, y - kCapHeight * s / 2, text, kInk, s);
    x += TextWidth(text, s) + 6 * kGlyphAdvance * s / 2;
  }
  Eigen::Index axis = 0;
  if (view.w.cwiseAbs().maxCoeff(&axis) > 0.999f) {
    label += view.w[axis] > 0 ? '+' : '-';
    label += static_cast<char>('X' + axis);
  } else {
    label += Printf("(%s, %s, %s)", FormatSigned(view.w.x(), 2).c_str(),
                    FormatSigned(view.w.y(), 2).c_str(), FormatSigned(view.w.z(), 2).c_str());
  }
  DrawText(canvas, x, y - kCapHeight * s / 2, label, kFaintInk, s);
}

// The colour bar's value at t in [0, 1] (bottom to top) and back: three linear segments.
struct BarScale {
  explicit BarScale(const ColorScale& c) {
    knots = {c.min_mm, c.band.lower_mm, c.band.upper_mm, c.max_mm};
    double total = 0;
    std::array<double, 3> span{};
    for (int k = 0; k < 3; ++k) {
      span[k] = std::max(0.0, knots[k + 1] - knots[k]);
      if (!std::isfinite(span[k])) span[k] = 0;
      total += span[k];
    }
    std::array<double, 3> weight{};
    double weights = 0;
    for (int k = 0; k < 3; ++k) {
      weight[k] = span[k] > 0 ? std::max(span[k] / total, 0.2) : 0;
      weights += weight[k];
    }
    frac = {0, 0, 0, 1};
    for (int k = 0; k < 3; ++k) {
      frac[k + 1] = weights > 0 ? frac[k] + weight[k] / weights : 1.0;
    }
    frac[3] = 1;
  }
  double Value(double t) const {
    for (int k = 0; k < 3; ++k) {
      if (t <= frac[k + 1] && frac[k + 1] > frac[k]) {
        return knots[k] + (t - frac[k]) / (frac[k + 1] - frac[k]) * (knots[k + 1] - knots[k]);
      }
    }
    return knots[3];
  }
  double T(double v) const {
    for (int k = 0; k < 3; ++k) {
      if (v <= knots[k + 1] && knots[k + 1] > knots[k]) {
        return frac[k] + (v - knots[k]) / (knots[k + 1] - knots[k]) * (frac[k + 1] - frac[k]);
      }
    }
    return v <= knots[0] ? 0.0 : 1.0;
  }
  std::array<double, 4> knots, frac;
};

void DrawColorBar(Canvas& canvas, const Layout& layout, const ColorScale& colors) {
  const int s = layout.scale;
  const Rect& bar = layout.bar;
  DrawText(canvas, layout.title[0], layout.title[1], "grinding error [mm]", kInk, s);

  const BarScale bs(colors);
  const int rows = bar.height();
  for (int r = 0; r < rows; ++r) {
    double v = bs.Value(rows > 1 ? 1.0 - static_cast<double>(r) / (rows - 1) : 1.0);
    if (r == 0) v = colors.max_mm;
    if (r == rows - 1) v = colors.min_mm;
    canvas.FillRect(bar.x0, bar.y0 + r, bar.x1, bar.y0 + r + 1,
                    ErrorColor(colors, static_cast<float>(v)));
  }
  canvas.Outline(bar.x0 - 1, bar.y0 - 1, bar.x1 + 1, bar.y1 + 1, kInk);

  // Ticks top to bottom; equal values merge; 0 is added where it lies strictly inside the band.
  std::vector<double> values = {colors.max_mm, colors.band.upper_mm};
  if (colors.band.lower_mm < 0 && colors.band.upper_mm > 0) values.push_back(0.0);
  values.push_back(colors.band.lower_mm);
  values.push_back(colors.min_mm);
  values.erase(std::unique(values.begin(), values.end()), values.end());
  const int decimals = ChooseDecimals(values);
  std::vector<int> tick_y, label_y;
  for (const double v : values) {
    const double t = std::clamp(bs.T(v), 0.0, 1.0);
    tick_y.push_back(bar.y0 + static_cast<int>(std::lround((1 - t) * (rows - 1))));
    label_y.push_back(tick_y.back() - kCapHeight * s / 2);
  }
  // Keep labels a line apart: push down from the top, then up from the bottom.
  const int gap = (kCapHeight + 3) * s;
  for (size_t k = 1; k < label_y.size(); ++k) {
    label_y[k] = std::max(label_y[k], label_y[k - 1] + gap);
  }
  for (size_t k = label_y.size(); k-- > 0;) {
    const int limit =
        k + 1 < label_y.size() ? label_y[k + 1] - gap : bar.y1 - 1 - kCapHeight * s / 2;
    label_y[k] = std::min(label_y[k], limit);
  }
  for (size_t k = 0; k < values.size(); ++k) {
    canvas.FillRect(bar.x1, tick_y[k], bar.x1 + 5 * s, tick_y[k] + s, kInk);
    const std::string number = FormatSigned(values[k], decimals);
    std::string text = number[0] == '+' || number[0] == '-' ? "" : " ";  // align the points
    text += number;
    text += " mm";
    DrawText(canvas, bar.x1 + 8 * s, label_y[k], text, kInk, s);
  }
}

void DrawLegend(Canvas& canvas, const Layout& layout, const ColorScale& colors, const Stats& st) {
  const int s = layout.scale;
  double total_area = 0;
  uint64_t total_count = 0;
  for (int c = 0; c < 4; ++c) {
    total_area += st.area_mm2[c];
    total_count += st.count[c];
  }
  const bool by_area = total_area > 0;
  const int x = layout.title[0];
  int y = layout.legend_y;
  DrawText(canvas, x, y, by_area ? "share by area" : "share by count", kInk, s);
  // Far colours for undercut and gouge (ErrorColor saturates beyond the scale), the band's middle
  // for ok.
  const double beyond = 1 + std::abs(colors.min_mm) + std::abs(colors.max_mm);
  struct Row {
    ErrorClass cls;
    const char* name;
    float d;
  };
  const Row rows[] = {
      {ErrorClass::kUndercut, "undercut", static_cast<float>(colors.max_mm + beyond)},
      {ErrorClass::kOk, "ok",
       static_cast<float>(0.5 * (colors.band.lower_mm + colors.band.upper_mm))},
      {ErrorClass::kGouge, "gouge", static_cast<float>(colors.min_mm - beyond)},
      {ErrorClass::kNoStock, "no stock", std::numeric_limits<float>::quiet_NaN()},
  };
  for (const Row& row : rows) {
    y += layout.line;
    const int c = static_cast<int>(row.cls);
    const double share =
        by_area ? (100.0 * st.area_mm2[c] / total_area)
        : total_count > 0
            ? (100.0 * static_cast<double>(st.count[c]) / static_cast<double>(total_count))
            : 0.0;
    const Rgb color = ErrorColor(colors, row.d);
    canvas.FillRect(x, y, x + kCapHeight * s, y + kCapHeight * s, color);
    canvas.Outline(x, y, x + kCapHeight * s, y + kCapHeight * s, kInk);
    DrawText(canvas, x + (kCapHeight + 4) * s, y, Printf("%-8s %5.1f %%", row.name, share), color,
             s);
  }
}

// --- PNG -----------------------------------------------------------------------------------------

struct PngSink {
  std::vector<uint8_t>* bytes;
};
struct PngErrorText {
  char text[256];
};

void PngWrite(png_structp png, png_bytep data, png_size_t length) {
  auto* sink = static_cast<PngSink*>(png_get_io_ptr(png));
  bool ok = true;
  try {
    sink->bytes->insert(sink->bytes->end(), data, data + length);
  } catch (...) {  // no exception may cross libpng's C frames
    ok = false;
  }
  if (!ok) png_error(png, "out of memory");
}
void PngFlush(png_structp) {}
void PngOnError(png_structp png, png_const_charp message) {
  auto* error = static_cast<PngErrorText*>(png_get_error_ptr(png));
  std::snprintf(error->text, sizeof(error->text), "%s", message);
  png_longjmp(png, 1);
}
void PngOnWarning(png_structp, png_const_charp) {}

// libpng reports errors by longjmp to the setjmp here: this frame and every frame between it and
// libpng hold only trivially destructible objects.
bool WritePngRows(png_structp png, png_infop info, const uint8_t* rgb, int w, int h,
                  PngSink* sink) {
  if (setjmp(png_jmpbuf(png))) return false;
  png_set_write_fn(png, sink, PngWrite, PngFlush);
  png_set_IHDR(png, info, static_cast<png_uint_32>(w), static_cast<png_uint_32>(h), 8,
               PNG_COLOR_TYPE_RGB, PNG_INTERLACE_NONE, PNG_COMPRESSION_TYPE_DEFAULT,
               PNG_FILTER_TYPE_DEFAULT);
  // Flat colours and smooth gradients: the "up" filter with fast zlib is several times quicker
  // than the adaptive filters at about the same size.
  png_set_filter(png, PNG_FILTER_TYPE_BASE, PNG_FILTER_UP);
  png_set_compression_level(png, 2);
  png_write_info(png, info);
  for (int y = 0; y < h; ++y) {
    png_write_row(png, const_cast<png_bytep>(rgb + static_cast<size_t>(y) * w * 3));
  }
  png_write_end(png, info);
  return true;
}

bool EncodePng(const uint8_t* rgb, int w, int h, PngSink* sink, PngErrorText* error) {
  png_structp png = png_create_write_struct(PNG_LIBPNG_VER_STRING, error, PngOnError, PngOnWarning);
  if (png == nullptr) return false;
  png_infop info = png_create_info_struct(png);
  const bool ok = info != nullptr && WritePngRows(png, info, rgb, w, h, sink);
  png_destroy_write_struct(&png, info != nullptr ? &info : nullptr);
  return ok;
}

}  // namespace

void WriteErrorMapPng(const std::filesystem::path& path, const WorkpieceModel& model,
                      const SurfelState& state, const ToleranceBand& band,
                      const ErrorMapOptions& options) {
  constexpr int kMinPx = 16, kMaxPx = 8192;
  if (options.width_px < kMinPx || options.width_px > kMaxPx || options.height_px < kMinPx ||
      options.height_px > kMaxPx) {
    throw Error(ErrorCode::kInvalidArgument, path.string(),
                Printf("image size %d x %d is outside [%d, %d] pixels", options.width_px,
                       options.height_px, kMinPx, kMaxPx));
  }
  const size_t n = model.size();
  if (n > std::numeric_limits<uint32_t>::max()) {  // the splatter lists surfels by 32-bit id
    throw Error(ErrorCode::kResourceExhausted, path.string(),
                Printf("%zu surfels are more than an error map can show (2^32 - 1)", n));
  }
  if (model.n_W.size() != n || state.d_mm.size() != n) {
    throw Error(ErrorCode::kInvalidArgument, path.string(),
                Printf("the model has %zu points and %zu normals and the state %zu "
                       "displacements; they must match",
                       n, model.n_W.size(), state.d_mm.size()));
  }

  const Stats stats = GatherStats(model, state, band);
  const ColorScale colors = MakeColorScale(band, stats.min_mm, stats.max_mm);
  const Layout layout(options.width_px, options.height_px);
  Canvas canvas(options.width_px, options.height_px);
  const int s = layout.scale;

  std::string header = GroupThousands(n) + (n == 1 ? " surfel" : " surfels");
  const int band_decimals = ChooseDecimals({band.lower_mm, band.upper_mm});
  header += "   tolerance band " + FormatSigned(band.lower_mm, band_decimals) + " to " +
            FormatSigned(band.upper_mm, band_decimals) + " mm";
  DrawText(canvas, layout.margin, layout.header_y, header, kInk, s);

  if (stats.points > 0) {
    const View view = ChooseView(model, state, stats);
    const Projection projection = Project(model, state, view);
    const Fit fit = FitPart(projection.all, layout.plot, layout.margin);
    Splat(model, state, view, projection, fit, colors, layout.plot, canvas);
    DrawScaleBarAndView(canvas, layout, fit, view);
  } else {
    const std::string note = n == 0 ? "no surfels" : "no surfel has a finite position";
    DrawText(canvas, layout.plot.x0 + (layout.plot.width() - TextWidth(note, s)) / 2,
             layout.plot.y0 + (layout.plot.height() - kCapHeight * s) / 2, note, kFaintInk, s);
  }
  DrawColorBar(canvas, layout, colors);
  DrawLegend(canvas, layout, colors, stats);

  std::vector<uint8_t> bytes;
  bytes.reserve(canvas.rgb.size() / 8);
  PngSink sink{&bytes};
  PngErrorText error{};
  if (!EncodePng(canvas.rgb.data(), canvas.w, canvas.h, &sink, &error)) {
    throw Error(ErrorCode::kInternal, path.string(),
                std::string("PNG encoding failed: ") +
                    (error.text[0] != 0 ? error.text : "libpng could not be initialised"));
  }
  AtomicFile file(path);
  file.Write(bytes.data(), bytes.size());
  file.Commit();
}

namespace {

// A perceptual-ish ramp (dark blue, teal, green, yellow) for fields without a tolerance band.
Rgb Ramp(double t) {
  static constexpr Rgb kStops[5] = {
      {40, 30, 110}, {40, 100, 170}, {40, 160, 130}, {150, 200, 60}, {250, 230, 40}};
  t = std::clamp(t, 0.0, 1.0) * 4;
  const int k = std::min(3, static_cast<int>(t));
  const double f = t - k;
  Rgb c;
  for (int i = 0; i < 3; ++i) {
    c[i] = static_cast<uint8_t>(std::lround(kStops[k][i] + (kStops[k + 1][i] - kStops[k][i]) * f));
  }
  return c;
}

}  // namespace

void WriteFieldPanelsPng(const std::filesystem::path& path, const std::string& title,
                         std::span<const FieldPanel> panels, int width_px, int height_px) {
  if (panels.empty() || width_px < 200 || height_px < 150 || width_px > 8192 || height_px > 8192) {
    throw Error(ErrorCode::kInvalidArgument, path.string(), "no panels or an unusable image size");
  }
  Canvas canvas(width_px, height_px);
  const int s = 2, margin = 16;
  DrawText(canvas, margin, margin, title, kInk, s);
  const int top = margin + 5 * kCapHeight * s, bottom = height_px - margin - 4 * kCapHeight * s;
  const int pw =
      (width_px - margin * (static_cast<int>(panels.size()) + 1)) / static_cast<int>(panels.size());
  for (size_t k = 0; k < panels.size(); ++k) {
    const FieldPanel& p = panels[k];
    const int x0 = margin + static_cast<int>(k) * (pw + margin);
    if (p.nx <= 0 || p.ny <= 0 || p.values.size() < static_cast<size_t>(p.nx) * p.ny) continue;
    float lo = INFINITY, hi = -INFINITY;
    auto valid = [&](size_t c) {
      return std::isfinite(p.values[c]) && (p.mask.empty() || p.mask[c] != 0);
    };
    for (size_t c = 0; c < static_cast<size_t>(p.nx) * p.ny; ++c) {
      if (!valid(c)) continue;
      lo = std::min(lo, p.values[c]);
      hi = std::max(hi, p.values[c]);
    }
    DrawText(canvas, x0, top - 2 * kCapHeight * s, p.title + " [" + p.unit + "]", kInk, s);
    // Fit the field's aspect ratio into the panel.
    const double fw = p.nx * p.dx_mm, fh = p.ny * p.dy_mm;
    const double scale = std::min(pw / fw, (bottom - top) / fh);
    const int iw = std::max(1, static_cast<int>(fw * scale)),
              ih = std::max(1, static_cast<int>(fh * scale));
    const int ox = x0 + (pw - iw) / 2, oy = top + ((bottom - top) - ih) / 2;
    for (int py = 0; py < ih; ++py) {
      const int j =
          std::min(p.ny - 1, static_cast<int>((ih - 1 - py) * p.ny / static_cast<double>(ih)));
      for (int px = 0; px < iw; ++px) {
        const int i = std::min(p.nx - 1, static_cast<int>(px * p.nx / static_cast<double>(iw)));
        const size_t c = i + static_cast<size_t>(p.nx) * j;
        const Rgb col =
            valid(c) ? Ramp(hi > lo ? (p.values[c] - lo) / (hi - lo) : 0.5) : Rgb{235, 235, 235};
        canvas.FillRect(ox + px, oy + py, ox + px + 1, oy + py + 1, col);
      }
    }
    canvas.Outline(ox - 1, oy - 1, ox + iw + 1, oy + ih + 1, kFaintInk);
    const std::string range = std::isfinite(lo) ? Printf("%.3g to %.3g %s", lo, hi, p.unit.c_str())
                                                : std::string("no data");
    DrawText(canvas, x0, bottom + kCapHeight * s, range, kInk, s);
    DrawText(canvas, x0, bottom + 2 * kCapHeight * s + 6,
             Printf("x %.1f to %.1f mm (belt), y %.1f to %.1f mm (axis)", p.x0_mm, p.x0_mm + fw,
                    p.y0_mm, p.y0_mm + fh),
             kFaintInk, 1);
  }
  std::vector<uint8_t> bytes;
  PngSink sink{&bytes};
  PngErrorText error{};
  if (!EncodePng(canvas.rgb.data(), canvas.w, canvas.h, &sink, &error)) {
    throw Error(ErrorCode::kInternal, path.string(), "PNG encoding failed");
  }
  AtomicFile file(path);
  file.Write(bytes.data(), bytes.size());
  file.Commit();
}

}  // namespace surfgrind::sim
