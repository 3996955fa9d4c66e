// The error-map renderer, checked on hand-built plates: where each region lands in the image and
// in which colour (expected colours from ErrorColor of the known d, positions from the known
// geometry, found relative to the part's bounding box in the image), the colour bar, the view
// side, degenerate input and the file handling.
#include "surfgrind/sim/io/error_map.h"

#include <gtest/gtest.h>
#include <png.h>
#include <unistd.h>

#include <Eigen/Core>
#include <Eigen/Geometry>
#include <algorithm>
#include <array>
#include <cmath>
#include <cstdint>
#include <filesystem>
#include <fstream>
#include <limits>
#include <string>
#include <vector>

#include "surfgrind/sim/error.h"
#include "surfgrind/sim/io/error_colors.h"

namespace surfgrind::sim {
namespace {

namespace fs = std::filesystem;

constexpr ToleranceBand kBand{-0.02, 0.02};
constexpr float kUndercutD = 0.1f, kOkD = 0.0f, kGougeD = -0.1f;

// --- Building parts by hand ---------------------------------------------------------------------

struct Part {
  WorkpieceModel model;
  SurfelState state;

  void Add(const Eigen::Vector3f& p, const Eigen::Vector3f& n, float d, float radius = 0.4f) {
    model.p_WB.push_back(p);
    model.n_W.push_back(n);
    model.area_mm2.push_back(0.25f);
    model.patch_id.push_back(0);
    model.t_u.push_back(Eigen::Vector3f::UnitX());
    model.t_v.push_back(n.cross(Eigen::Vector3f::UnitX()));
    model.neighbours.push_back({-1, -1, -1, -1});
    model.radius_mm.push_back(radius);
    model.d0_mm.push_back(d);
    model.kind.push_back(SurfelKind::kGrid);
    state.d_mm.push_back(d);
    state.n_WD.push_back(n);
    state.flags.push_back(std::isfinite(d) ? 0 : kFlagNoStock);
  }
};

// The test plate: 100 x 50 mm in z = 0, spacing 0.5 mm, discs of 0.4 mm, normals `normal_z` * z.
// Left half (x < 50) undercut, right half ok, and a gouge square x in [70, 80], y in [35, 45]
// (in the upper right, so that a mirrored view shows).
constexpr float kPlateW = 100, kPlateH = 50, kSpacing = 0.5f, kRadius = 0.4f;

bool InGougeSquare(float x, float y) { return x >= 70 && x <= 80 && y >= 35 && y <= 45; }

float PlateD(float x, float y) {
  if (InGougeSquare(x, y)) return kGougeD;
  return x < 50 ? kUndercutD : kOkD;
}

Part MakePlate(float normal_z = 1, float (*d_of)(float, float) = PlateD) {
  Part part;
  const int nu = static_cast<int>(kPlateW / kSpacing) + 1,
            nv = static_cast<int>(kPlateH / kSpacing) + 1;
  for (int j = 0; j < nv; ++j) {
    for (int i = 0; i < nu; ++i) {
      const float x = static_cast<float>(i) * kSpacing, y = static_cast<float>(j) * kSpacing;
      part.Add({x, y, 0}, {0, 0, normal_z}, d_of(x, y), kRadius);
      auto& nb = part.model.neighbours.back();
      const int id = j * nu + i;
      nb = {i > 0 ? id - 1 : -1, i + 1 < nu ? id + 1 : -1, j > 0 ? id - nu : -1,
            j + 1 < nv ? id + nu : -1};
    }
  }
  return part;
}

ColorScale PlateScale() { return MakeColorScale(kBand, kGougeD, kUndercutD); }

// --- Reading the image back ---------------------------------------------------------------------

struct Image {
  int w = 0, h = 0;
  std::vector<uint8_t> rgb;
  Rgb At(int x, int y) const {
    const size_t k = (static_cast<size_t>(y) * w + x) * 3;
    return {rgb[k], rgb[k + 1], rgb[k + 2]};
  }
};

Image ReadPng(const fs::path& path) {
  png_image png{};
  png.version = PNG_IMAGE_VERSION;
  Image image;
  if (!png_image_begin_read_from_file(&png, path.c_str())) {
    ADD_FAILURE() << path << " is not a readable PNG: " << png.message;
    return image;
  }
  png.format = PNG_FORMAT_RGB;
  image.rgb.resize(PNG_IMAGE_SIZE(png));
  if (!png_image_finish_read(&png, nullptr, image.rgb.data(), 0, nullptr)) {
    ADD_FAILURE() << path << " cannot be decoded: " << png.message;
    png_image_free(&png);
    return Image{};
  }
  image.w = static_cast<int>(png.width);
  image.h = static_cast<int>(png.height);
  return image;
}

int Saturation(const Rgb& c) {
  return *std::max_element(c.begin(), c.end()) - *std::min_element(c.begin(), c.end());
}

bool Near(const Rgb& a, const Rgb& b, int tolerance = 2) {
  for (int k = 0; k < 3; ++k) {
    if (std::abs(a[k] - b[k]) > tolerance) return false;
  }
  return true;
}

// `got` is `color` shaded by a factor in [0.65, 1] (the renderer's head-light).
bool IsShadeOf(const Rgb& got, const Rgb& color) {
  double gc = 0, cc = 0;
  for (int k = 0; k < 3; ++k) {
    gc += got[k] * color[k];
    cc += color[k] * color[k];
  }
  const double f = cc > 0 ? gc / cc : 1;
  if (f < 0.64 || f > 1.01) return false;
  for (int k = 0; k < 3; ++k) {
    if (std::abs(got[k] - color[k] * f) > 3) return false;
  }
  return true;
}

std::string Str(const Rgb& c) {
  return "(" + std::to_string(c[0]) + ", " + std::to_string(c[1]) + ", " + std::to_string(c[2]) +
         ")";
}

// The part is drawn in the left three quarters in saturated colours (text and scale bar are grey):
// its bounding box there, inclusive pixel indices.
struct Box {
  int x0 = std::numeric_limits<int>::max(), y0 = std::numeric_limits<int>::max();
  int x1 = -1, y1 = -1;
  bool empty() const { return x1 < x0; }
};

Box PartBox(const Image& image) {
  Box box;
  for (int y = 0; y < image.h; ++y) {
    for (int x = 0; x < image.w * 3 / 4; ++x) {
      if (Saturation(image.At(x, y)) > 40) {
        box.x0 = std::min(box.x0, x);
        box.x1 = std::max(box.x1, x);
        box.y0 = std::min(box.y0, y);
        box.y1 = std::max(box.y1, y);
      }
    }
  }
  return box;
}

// Where plate point (x, y) appears in a top view (+x right, +y up): the box spans the discs, i.e.
// [-r, W + r] x [-r, H + r].
std::array<int, 2> PlatePixel(const Box& box, float x, float y) {
  const double fx = (x + kRadius) / (kPlateW + 2 * kRadius);
  const double fy = (kPlateH + kRadius - y) / (kPlateH + 2 * kRadius);
  return {box.x0 + static_cast<int>(fx * (box.x1 - box.x0 + 1)),
          box.y0 + static_cast<int>(fy * (box.y1 - box.y0 + 1))};
}

// Checks a 5 x 5 block of pixels around plate point (x, y).
void ExpectColourAt(const Image& image, const Box& box, float x, float y, const Rgb& expected) {
  const auto [px, py] = PlatePixel(box, x, y);
  for (int dy = -2; dy <= 2; ++dy) {
    for (int dx = -2; dx <= 2; ++dx) {
      const Rgb got = image.At(px + dx, py + dy);
      EXPECT_TRUE(Near(got, expected))
          << "plate point (" << x << ", " << y << ") at pixel (" << px + dx << ", " << py + dy
          << "): got " << Str(got) << ", expected " << Str(expected);
    }
  }
}

// The centroid of the pixels in the left three quarters within `tolerance` of `color`.
std::array<double, 2> Centroid(const Image& image, const Rgb& color, int* count = nullptr) {
  double sx = 0, sy = 0;
  int n = 0;
  for (int y = 0; y < image.h; ++y) {
    for (int x = 0; x < image.w * 3 / 4; ++x) {
      if (Near(image.At(x, y), color, 3)) {
        sx += x;
        sy += y;
        ++n;
      }
    }
  }
  if (count != nullptr) *count = n;
  return n > 0 ? std::array<double, 2>{sx / n, sy / n} : std::array<double, 2>{0, 0};
}

// The colour bar: the longest vertical run of saturated pixels in the right quarter.
struct BarRun {
  int x = -1, y0 = 0, y1 = -1;  // inclusive
  int length() const { return y1 - y0 + 1; }
};

BarRun ColourBar(const Image& image) {
  BarRun best;
  for (int x = image.w * 3 / 4; x < image.w; ++x) {
    int start = -1;
    for (int y = 0; y <= image.h; ++y) {
      const bool in = y < image.h && Saturation(image.At(x, y)) > 40;
      if (in && start < 0) start = y;
      if (!in && start >= 0) {
        if (y - start > best.length()) best = {x, start, y - 1};
        start = -1;
      }
    }
  }
  return best;
}

// --- Fixture ------------------------------------------------------------------------------------

class ErrorMap : public ::testing::Test {
 protected:
  void SetUp() override {
    const auto* info = ::testing::UnitTest::GetInstance()->current_test_info();
    dir_ = fs::path(::testing::TempDir()) /
           ("error_map_test_" + std::to_string(::getpid()) + "_" + info->name());
    fs::remove_all(dir_);
    fs::create_directories(dir_);
  }
  void TearDown() override {
    std::error_code ignored;
    fs::remove_all(dir_, ignored);
  }

  // Renders and reads back.
  Image Render(const Part& part, const ErrorMapOptions& options = {}) {
    const fs::path path = dir_ / "map.png";
    WriteErrorMapPng(path, part.model, part.state, kBand, options);
    return ReadPng(path);
  }

  fs::path dir_;
};

// --- Tests --------------------------------------------------------------------------------------

TEST_F(ErrorMap, WritesAnImageOfTheDefaultSize) {
  const Image image = Render(MakePlate());
  EXPECT_EQ(image.w, 1280);
  EXPECT_EQ(image.h, 800);
}

TEST_F(ErrorMap, WritesAnImageOfTheRequestedSize) {
  const Image image = Render(MakePlate(), {.width_px = 640, .height_px = 400});
  EXPECT_EQ(image.w, 640);
  EXPECT_EQ(image.h, 400);
  EXPECT_FALSE(PartBox(image).empty());
}

TEST_F(ErrorMap, KeepsThePlatesAspectRatio) {
  const Image image = Render(MakePlate());
  const Box box = PartBox(image);
  ASSERT_FALSE(box.empty());
  const double aspect = static_cast<double>(box.x1 - box.x0 + 1) / (box.y1 - box.y0 + 1);
  EXPECT_NEAR(aspect, (kPlateW + 2 * kRadius) / (kPlateH + 2 * kRadius), 0.03);
  EXPECT_GT(box.x1 - box.x0, image.w / 2) << "the plate should fill most of the part's area";
  EXPECT_LT(box.x1, image.w * 3 / 4) << "the part stays left of the colour bar";
}

TEST_F(ErrorMap, ShowsUndercutHalfInUndercutColours) {
  const Image image = Render(MakePlate());
  const Box box = PartBox(image);
  ASSERT_FALSE(box.empty());
  const Rgb expected = ErrorColor(PlateScale(), kUndercutD);
  for (const float x : {5.0f, 25.0f, 45.0f}) {
    for (const float y : {5.0f, 25.0f, 45.0f}) ExpectColourAt(image, box, x, y, expected);
  }
}

TEST_F(ErrorMap, ShowsOkHalfInOkColours) {
  const Image image = Render(MakePlate());
  const Box box = PartBox(image);
  ASSERT_FALSE(box.empty());
  const Rgb expected = ErrorColor(PlateScale(), kOkD);
  for (const float x : {55.0f, 65.0f, 90.0f}) {
    for (const float y : {5.0f, 25.0f}) ExpectColourAt(image, box, x, y, expected);
  }
  ExpectColourAt(image, box, 90, 45, expected);
}

TEST_F(ErrorMap, ShowsGougeSquareInGougeColoursAtItsPlace) {
  const Image image = Render(MakePlate());
  const Box box = PartBox(image);
  ASSERT_FALSE(box.empty());
  const Rgb expected = ErrorColor(PlateScale(), kGougeD);
  ExpectColourAt(image, box, 75, 40, expected);
  ExpectColourAt(image, box, 72, 37, expected);
  ExpectColourAt(image, box, 78, 43, expected);
  // Seen from above, not mirrored: the square is in the upper right, so its mirror images hold ok.
  ExpectColourAt(image, box, 75, 10, ErrorColor(PlateScale(), kOkD));
  ExpectColourAt(image, box, 25, 40, ErrorColor(PlateScale(), kUndercutD));
}

TEST_F(ErrorMap, ShadesTiltedSurfelsDarkerButKeepsTheirHue) {
  Part part = MakePlate();
  const Eigen::Vector3f tilted(0, std::sin(1.0471976f), std::cos(1.0471976f));  // 60 deg off +z
  for (size_t i = 0; i < part.model.size(); ++i) {
    if (part.model.p_WB[i].x() >= 50) part.state.n_WD[i] = tilted;
  }
  const Image image = Render(part);
  const Box box = PartBox(image);
  ASSERT_FALSE(box.empty());
  const Rgb ok = ErrorColor(PlateScale(), kOkD);
  const double f = 0.65 + 0.35 * 0.5;  // colour x (0.65 + 0.35 |n . view|)
  const Rgb shaded{static_cast<uint8_t>(std::lround(ok[0] * f)),
                   static_cast<uint8_t>(std::lround(ok[1] * f)),
                   static_cast<uint8_t>(std::lround(ok[2] * f))};
  ExpectColourAt(image, box, 60, 20, shaded);
  ExpectColourAt(image, box, 25, 20, ErrorColor(PlateScale(), kUndercutD));  // untilted: full
}

TEST_F(ErrorMap, DrawsNoStockSurfelsGrey) {
  Part part = MakePlate(1, [](float x, float y) {
    return x > 10 && x < 30 && y > 10 && y < 30 ? std::numeric_limits<float>::quiet_NaN()
                                                : PlateD(x, y);
  });
  const Image image = Render(part);
  const Box box = PartBox(image);
  ASSERT_FALSE(box.empty());
  ExpectColourAt(image, box, 20, 20,
                 ErrorColor(PlateScale(), std::numeric_limits<float>::quiet_NaN()));
  ExpectColourAt(image, box, 40, 40, ErrorColor(PlateScale(), kUndercutD));
}

TEST_F(ErrorMap, ColourBarRunsFromUndercutAtTopToGougeAtBottom) {
  const Image image = Render(MakePlate());
  const BarRun bar = ColourBar(image);
  ASSERT_GT(bar.length(), image.h / 3) << "no colour bar in the right quarter";
  const ColorScale scale = PlateScale();
  EXPECT_TRUE(Near(image.At(bar.x, bar.y0), ErrorColor(scale, kUndercutD)))
      << "top " << Str(image.At(bar.x, bar.y0));
  EXPECT_TRUE(Near(image.At(bar.x, bar.y1), ErrorColor(scale, kGougeD)))
      << "bottom " << Str(image.At(bar.x, bar.y1));
  // The ok greens lie between, with the band's middle colour somewhere in the middle third.
  bool ok_mid = false;
  const int third = bar.length() / 3;
  for (int y = bar.y0 + third; y <= bar.y1 - third; ++y) {
    ok_mid = ok_mid || Near(image.At(bar.x, y), ErrorColor(scale, 0.0f), 6);
  }
  EXPECT_TRUE(ok_mid) << "no ok colour in the bar's middle third";
}

TEST_F(ErrorMap, SeesAPlateWhoseNormalsFaceDownFromBelow) {
  const Image top = Render(MakePlate(+1));
  const Image bottom = Render(MakePlate(-1));
  const ColorScale scale = PlateScale();
  // Orientation-free: the turn from the undercut half to the gouge square, about the part's
  // centre, changes sense when the plate is seen from the other side.
  const auto turn = [&](const Image& image) {
    const Box box = PartBox(image);
    const double cx = 0.5 * (box.x0 + box.x1), cy = 0.5 * (box.y0 + box.y1);
    int n_under = 0, n_gouge = 0;
    const auto a = Centroid(image, ErrorColor(scale, kUndercutD), &n_under);
    const auto b = Centroid(image, ErrorColor(scale, kGougeD), &n_gouge);
    EXPECT_GT(n_under, 1000);
    EXPECT_GT(n_gouge, 100);
    return (a[0] - cx) * (b[1] - cy) - (a[1] - cy) * (b[0] - cx);
  };
  EXPECT_GT(turn(top), 0) << "seen from above, the image must not be mirrored";
  EXPECT_LT(turn(bottom), 0) << "seen from below, the plate's top view appears mirrored";
}

TEST_F(ErrorMap, LooksAtTheGroundFaceOfAClosedPart) {
  // A closed slab: its top (z = 5, normals up) ground into gouge, its bottom (z = -5, normals
  // down, a little larger, so more normals face down) untouched undercut. The map must show
  // what was ground, so it views from +z: the centre is gouge. Ungrounded, the same part would
  // be seen from below (most normals face down).
  Part part;
  for (float x = 0; x <= 40; x += kSpacing) {
    for (float y = 0; y <= 20; y += kSpacing) {
      part.Add({x, y, 5}, {0, 0, 1}, kUndercutD);
      part.state.d_mm.back() = kGougeD;  // ground from the stock
    }
  }
  for (float x = -1; x <= 41; x += kSpacing) {
    for (float y = -1; y <= 21; y += kSpacing) part.Add({x, y, -5}, {0, 0, -1}, kUndercutD);
  }
  const Image image = Render(part);
  ExpectColourAt(image, PartBox(image), 20, 10, ErrorColor(PlateScale(), kGougeD));
}

TEST_F(ErrorMap, HidesFartherSurfelsBehindNearerOnes) {
  // A gouge patch 5 mm under the plate, stored after it (so painter's order would show it).
  Part below = MakePlate();
  Part above = MakePlate();
  for (float x = 10; x <= 20; x += kSpacing) {
    for (float y = 10; y <= 20; y += kSpacing) {
      below.Add({x, y, -5}, {0, 0, 1}, kGougeD);
      above.Add({x, y, 5}, {0, 0, 1}, kGougeD);
    }
  }
  const Image hidden = Render(below);
  ExpectColourAt(hidden, PartBox(hidden), 15, 15, ErrorColor(PlateScale(), kUndercutD));
  const Image shown = Render(above);
  ExpectColourAt(shown, PartBox(shown), 15, 15, ErrorColor(PlateScale(), kGougeD));
}

TEST_F(ErrorMap, WritesAValidImageForAnEmptyModel) {
  const Image image = Render(Part{});
  EXPECT_EQ(image.w, 1280);
  EXPECT_EQ(image.h, 800);
  EXPECT_TRUE(PartBox(image).empty());
  const BarRun bar = ColourBar(image);
  EXPECT_GT(bar.length(), image.h / 3) << "the colour bar is drawn without surfels too";
  // The band alone spans the scale: ok greens at both ends.
  const ColorScale band_only = MakeColorScale(kBand, std::nan(""), std::nan(""));
  EXPECT_TRUE(Near(image.At(bar.x, bar.y0), ErrorColor(band_only, 0.02f)));
  bool note = false;  // "no surfels" in the middle of the part's area
  for (int y = image.h / 2 - 30; y < image.h / 2 + 30; ++y) {
    for (int x = image.w * 3 / 8 - 100; x < image.w * 3 / 8 + 100; ++x) {
      note = note || image.At(x, y)[0] < 200;
    }
  }
  EXPECT_TRUE(note);
}

TEST_F(ErrorMap, SurvivesDegenerateExtents) {
  const ColorScale scale = MakeColorScale(kBand, kUndercutD, kUndercutD);
  const Rgb expected = ErrorColor(scale, kUndercutD);
  Part one, line, same, no_radius;
  one.Add({1, 2, 3}, {0, 0, 1}, kUndercutD);
  for (int i = 0; i < 100; ++i) {
    line.Add({static_cast<float>(i), 0, 0}, {0, 0, 1}, kUndercutD);
    same.Add({5, 5, 5}, {0, 1, 0}, kUndercutD);
    no_radius.Add({7, 7, 7}, {1, 0, 0}, kUndercutD, 0.0f);
  }
  for (const Part* part : {&one, &line, &same, &no_radius}) {
    const Image image = Render(*part);
    ASSERT_EQ(image.w, 1280);
    int count = 0;  // the discs face the viewer or not: any shade of the colour
    for (int y = 0; y < image.h; ++y) {
      for (int x = 0; x < image.w * 3 / 4; ++x) count += IsShadeOf(image.At(x, y), expected);
    }
    EXPECT_GT(count, 0) << "the part is drawn, at least a pixel per surfel";
  }
}

TEST_F(ErrorMap, ThrowsNamingThePathWhenTheFolderDoesNotExist) {
  const fs::path path = dir_ / "missing" / "map.png";
  const Part plate = MakePlate();
  try {
    WriteErrorMapPng(path, plate.model, plate.state, kBand);
    FAIL() << "expected surfgrind::Error";
  } catch (const Error& e) {
    EXPECT_NE(std::string(e.what()).find(path.string()), std::string::npos) << e.what();
  }
  EXPECT_TRUE(fs::is_empty(dir_));
}

TEST_F(ErrorMap, RejectsAnUnusableImageSize) {
  const Part plate = MakePlate();
  EXPECT_THROW(WriteErrorMapPng(dir_ / "map.png", plate.model, plate.state, kBand,
                                {.width_px = 0, .height_px = 800}),
               Error);
  EXPECT_FALSE(fs::exists(dir_ / "map.png"));
}

TEST_F(ErrorMap, ReplacesTheFileAtomicallyLeavingNoTemporaryFiles) {
  const fs::path path = dir_ / "map.png";
  std::ofstream(path) << "an older, broken map";
  const Part plate = MakePlate();
  WriteErrorMapPng(path, plate.model, plate.state, kBand);
  WriteErrorMapPng(path, plate.model, plate.state, kBand);
  std::vector<std::string> names;
  for (const auto& entry : fs::directory_iterator(dir_)) names.push_back(entry.path().filename());
  EXPECT_EQ(names, std::vector<std::string>{"map.png"});
  EXPECT_EQ(ReadPng(path).w, 1280);
}

}  // namespace
}  // namespace surfgrind::sim
