// Tests of the software rasterizer (sim/render.hpp) and its meshes (sim/render_mesh.hpp).
#include <gtest/gtest.h>

#include <cmath>
#include <cstdlib>
#include <limits>
#include <map>
#include <numbers>
#include <tuple>
#include <vector>

#include "sim/render.hpp"
#include "sim/render_mesh.hpp"

namespace qualm::sim {
namespace {

constexpr float kPi = std::numbers::pi_v<float>;

std::uint8_t u8(float c) {
  return static_cast<std::uint8_t>(std::clamp(c, 0.f, 1.f) * 255.f + 0.5f);
}

// Expects a pixel to be within tol of an RGB colour in [0, 1].
void expect_pixel_near(const Rgb8Image& img, int x, int y, const Eigen::Vector3f& rgb,
                       int tol = 1) {
  const auto px = img.at(x, y);
  for (int c = 0; c < 3; ++c)
    EXPECT_NEAR(px[c], u8(rgb[c]), tol) << "pixel (" << x << ", " << y << ") channel " << c;
}

// Pixels where two images of the same size differ.
int differing_pixels(const Rgb8Image& a, const Rgb8Image& b) {
  int n = 0;
  for (std::size_t i = 0; i < a.pixels.size(); i += 3)
    n += a.pixels[i] != b.pixels[i] || a.pixels[i + 1] != b.pixels[i + 1] ||
         a.pixels[i + 2] != b.pixels[i + 2];
  return n;
}

Eigen::Vector3f gradient_at_row(const Lighting& l, int y, int height) {
  const float t = (static_cast<float>(y) + 0.5f) / static_cast<float>(height);
  return l.background_top + t * (l.background_bottom - l.background_top);
}

RenderItem box(const Eigen::Vector3f& half, const Eigen::Vector3f& at,
               const Eigen::Vector3f& color) {
  RenderItem item;
  item.shape = Shape::Box;
  item.size = half;
  item.pose = Eigen::Translation3f(at) * Eigen::Isometry3f::Identity();
  item.material.color = color;
  return item;
}

// Camera on -Y looking at the origin; light travelling along +Y hits faces that look at the
// camera head-on.
Camera front_camera(int size = 64) {
  Camera cam;
  cam.eye = {0.f, -1.f, 0.f};
  cam.target = {0.f, 0.f, 0.f};
  cam.up = {0.f, 0.f, 1.f};
  cam.width = cam.height = size;
  return cam;
}

Lighting head_on_light() {
  Lighting l;
  l.direction = {0.f, 1.f, 0.f};
  l.intensity = 0.6f;
  l.ambient = 0.3f;
  return l;
}

// A LIBERO-like tabletop: table, floor, walls, fixtures, objects and a gripper.
std::vector<RenderItem> tabletop(Pattern table_pattern, const Eigen::Vector3f& table_color) {
  std::vector<RenderItem> items;
  RenderItem table = box({0.45f, 0.35f, 0.02f}, {0.f, 0.f, -0.02f}, table_color);
  table.material.pattern = table_pattern;
  table.material.color2 = {0.45f, 0.3f, 0.2f};
  table.material.pattern_scale = 0.08f;
  items.push_back(table);
  items.push_back(box({1.5f, 1.5f, 0.01f}, {0.f, 0.f, -0.8f}, {0.4f, 0.4f, 0.42f}));  // floor
  items.push_back(box({1.5f, 0.01f, 1.f}, {0.f, 1.f, 0.f}, {0.75f, 0.72f, 0.65f}));   // wall
  items.push_back(box({0.06f, 0.06f, 0.04f}, {0.15f, 0.1f, 0.04f}, {0.2f, 0.3f, 0.8f}));
  RenderItem ball;
  ball.shape = Shape::Sphere;
  ball.size = {0.03f, 0.f, 0.f};
  ball.pose.translation() = Eigen::Vector3f(-0.1f, -0.05f, 0.03f);
  ball.material.color = {0.9f, 0.2f, 0.1f};
  items.push_back(ball);
  RenderItem can;
  can.shape = Shape::Cylinder;
  can.size = {0.025f, 0.05f, 0.f};
  can.pose.translation() = Eigen::Vector3f(0.05f, -0.1f, 0.05f);
  can.material.color = {0.2f, 0.8f, 0.3f};
  items.push_back(can);
  return items;
}

Camera agent_view() {
  Camera cam;
  cam.eye = {0.f, -0.7f, 0.55f};
  cam.target = {0.f, 0.f, 0.05f};
  cam.fov_y_deg = 50.f;
  return cam;
}

TEST(Render, HeadOnBoxHasAmbientPlusDiffuseColourAndCornerIsBackground) {
  const Eigen::Vector3f red{0.6f, 0.1f, 0.1f};
  const std::vector<RenderItem> items{box({0.1f, 0.1f, 0.1f}, {0.f, 0.f, 0.f}, red)};
  const Lighting light = head_on_light();
  Renderer renderer;
  Rgb8Image img;
  renderer.render(items, front_camera(), light, img);
  ASSERT_EQ(img.width, 64);
  ASSERT_EQ(img.height, 64);
  ASSERT_EQ(img.pixels.size(), 64u * 64u * 3u);
  expect_pixel_near(img, 32, 32, (light.ambient + light.intensity) * red);
  expect_pixel_near(img, 0, 0, gradient_at_row(light, 0, 64));
  expect_pixel_near(img, 63, 63, gradient_at_row(light, 63, 64));
}

TEST(Render, FaceLitFromBehindGetsAmbientOnly) {
  const Eigen::Vector3f red{0.6f, 0.1f, 0.1f};
  const std::vector<RenderItem> items{box({0.1f, 0.1f, 0.1f}, {0.f, 0.f, 0.f}, red)};
  Lighting light = head_on_light();
  light.direction = {0.f, -1.f, 0.f};
  Renderer renderer;
  Rgb8Image img;
  renderer.render(items, front_camera(), light, img);
  expect_pixel_near(img, 32, 32, light.ambient * red);
}

TEST(Render, NearerObjectWinsWhateverTheDrawOrder) {
  const Eigen::Vector3f red{0.8f, 0.f, 0.f}, blue{0.f, 0.f, 0.8f};
  const RenderItem near_red = box({0.05f, 0.05f, 0.05f}, {0.f, -0.2f, 0.f}, red);
  const RenderItem far_blue = box({0.2f, 0.05f, 0.2f}, {0.f, 0.2f, 0.f}, blue);
  const Lighting light = head_on_light();
  Renderer renderer;
  for (const auto& items :
       {std::vector<RenderItem>{near_red, far_blue}, std::vector<RenderItem>{far_blue, near_red}}) {
    Rgb8Image img;
    renderer.render(items, front_camera(), light, img);
    expect_pixel_near(img, 32, 32, (light.ambient + light.intensity) * red);
    // Beside the red box, the larger blue one shows.
    expect_pixel_near(img, 32 - 8, 32, (light.ambient + light.intensity) * blue);
  }
}

TEST(Render, OverlappingItemsOfOneMeshUseTheDepthBufferNotTheItemOrder) {
  // Two boxes at the same view depth of their origins but one much thicker toward the camera.
  const Eigen::Vector3f green{0.f, 0.7f, 0.f}, grey{0.5f, 0.5f, 0.5f};
  const RenderItem thick = box({0.05f, 0.15f, 0.05f}, {0.f, 0.f, 0.f}, green);
  const RenderItem wide = box({0.2f, 0.05f, 0.2f}, {0.f, 0.f, 0.f}, grey);
  const Lighting light = head_on_light();
  Renderer renderer;
  Rgb8Image a, b;
  renderer.render(std::vector<RenderItem>{thick, wide}, front_camera(), light, a);
  renderer.render(std::vector<RenderItem>{wide, thick}, front_camera(), light, b);
  expect_pixel_near(a, 32, 32, (light.ambient + light.intensity) * green);
  EXPECT_EQ(a.pixels, b.pixels);
}

TEST(Render, EnvironmentChangesChangeTheImageAndRenderingIsDeterministic) {
  const Camera cam = agent_view();
  const Lighting light;
  Renderer renderer;
  Rgb8Image base, again, other_renderer_img;
  const auto nominal = tabletop(Pattern::Wood, {0.7f, 0.5f, 0.3f});
  renderer.render(nominal, cam, light, base);
  renderer.render(nominal, cam, light, again);
  EXPECT_EQ(base.pixels, again.pixels);
  Renderer other;
  other.render(nominal, cam, light, other_renderer_img);
  EXPECT_EQ(base.pixels, other_renderer_img.pixels);

  const int table_pixels_lower_bound = 64 * 64 / 10;
  Rgb8Image changed;
  for (Pattern p : {Pattern::Solid, Pattern::Checker, Pattern::Stripes, Pattern::Noise}) {
    renderer.render(tabletop(p, {0.7f, 0.5f, 0.3f}), cam, light, changed);
    EXPECT_GT(differing_pixels(base, changed), table_pixels_lower_bound)
        << "pattern " << static_cast<int>(p);
  }
  renderer.render(tabletop(Pattern::Wood, {0.3f, 0.3f, 0.35f}), cam, light, changed);
  EXPECT_GT(differing_pixels(base, changed), table_pixels_lower_bound) << "table colour";

  Lighting dim = light;
  dim.intensity = 0.4f;
  renderer.render(nominal, cam, dim, changed);
  EXPECT_GT(differing_pixels(base, changed), 64 * 64 / 4) << "light intensity";
  Lighting turned = light;
  turned.direction = {0.5f, 0.4f, -0.6f};
  renderer.render(nominal, cam, turned, changed);
  EXPECT_GT(differing_pixels(base, changed), 64 * 64 / 10) << "light direction";

  // And after all that cache traffic, the nominal scene still gives the same bytes.
  renderer.render(nominal, cam, light, again);
  EXPECT_EQ(base.pixels, again.pixels);
}

TEST(Render, EveryPatternVariesAcrossTheTable) {
  Camera cam;  // straight down onto the table top
  cam.eye = {0.f, 0.f, 1.f};
  cam.target = {0.f, 0.f, 0.f};
  cam.up = {0.f, 1.f, 0.f};
  cam.fov_y_deg = 40.f;
  Lighting light;
  light.direction = {0.f, 0.f, -1.f};
  Renderer renderer;
  for (Pattern p :
       {Pattern::Solid, Pattern::Checker, Pattern::Wood, Pattern::Stripes, Pattern::Noise}) {
    RenderItem table = box({0.45f, 0.45f, 0.02f}, {0.f, 0.f, -0.02f}, {0.8f, 0.6f, 0.4f});
    table.material.pattern = p;
    table.material.color2 = {0.2f, 0.2f, 0.3f};
    table.material.pattern_scale = 0.1f;
    Rgb8Image img;
    renderer.render(std::span(&table, 1), cam, light, img);
    std::map<std::tuple<int, int, int>, int> colours;
    for (std::size_t i = 0; i < img.pixels.size(); i += 3)
      ++colours[{img.pixels[i], img.pixels[i + 1], img.pixels[i + 2]}];
    if (p == Pattern::Solid)
      EXPECT_EQ(colours.size(), 1u);  // the table fills the view, lit uniformly
    else
      EXPECT_GE(colours.size(), 2u) << "pattern " << static_cast<int>(p);
    // Checker and stripes are two-colour: exactly color and color2, lit.
    if (p == Pattern::Checker || p == Pattern::Stripes) {
      EXPECT_EQ(colours.size(), 2u);
      for (const Eigen::Vector3f& c : {table.material.color, table.material.color2}) {
        const Eigen::Vector3f lit = (light.ambient + light.intensity) * c;
        EXPECT_TRUE(colours.contains({u8(lit.x()), u8(lit.y()), u8(lit.z())}))
            << "pattern " << static_cast<int>(p);
      }
    }
  }
}

TEST(Render, NearPlaneCrossingFaceIsClippedNotSmeared) {
  // A wrist-like camera at the origin looking along +Y; a box whose inner face (x = 0.01)
  // runs from behind the camera to 5 cm ahead of it.
  Camera cam;
  cam.eye = {0.f, 0.f, 0.f};
  cam.target = {0.f, 1.f, 0.f};
  cam.up = {0.f, 0.f, 1.f};
  const Eigen::Vector3f orange{0.9f, 0.5f, 0.1f};
  const std::vector<RenderItem> items{box({0.02f, 0.05f, 0.02f}, {0.03f, 0.f, 0.f}, orange)};
  Lighting light;
  light.direction = {1.f, 0.f, 0.f};  // hits the inner face head-on
  Renderer renderer;
  Rgb8Image img, empty;
  renderer.render(items, cam, light, img);
  renderer.render({}, cam, light, empty);
  const Eigen::Vector3f lit = (light.ambient + light.intensity) * orange;
  expect_pixel_near(img, 60, 32, lit);  // right of centre: the face, close up
  expect_pixel_near(img, 5, 32, gradient_at_row(light, 32, 64));   // left: background
  expect_pixel_near(img, 32, 32, gradient_at_row(light, 32, 64));  // straight ahead: nothing
  const int covered = differing_pixels(img, empty);
  // Ahead of the camera the face covers columns from about 43 rightwards.
  EXPECT_GT(covered, 64 * 10);
  EXPECT_LT(covered, 64 * 64 / 2);
}

TEST(Render, FloorRunningUnderAndBehindTheCameraFillsOnlyTheLowerHalf) {
  Camera cam;
  cam.eye = {0.f, 0.f, 0.05f};
  cam.target = {0.f, 1.f, 0.05f};
  const Eigen::Vector3f grey{0.5f, 0.5f, 0.5f};
  const std::vector<RenderItem> items{box({5.f, 5.f, 0.01f}, {0.f, 0.f, -0.01f}, grey)};
  Lighting light;
  light.direction = {0.f, 0.f, -1.f};
  Renderer renderer;
  Rgb8Image img;
  renderer.render(items, cam, light, img);
  EXPECT_GT(renderer.last_stats().triangles_clipped, 0);
  for (int x : {0, 31, 63}) {
    expect_pixel_near(img, x, 0, gradient_at_row(light, 0, 64));
    expect_pixel_near(img, x, 30, gradient_at_row(light, 30, 64));
    expect_pixel_near(img, x, 36, (light.ambient + light.intensity) * grey);
    expect_pixel_near(img, x, 63, (light.ambient + light.intensity) * grey);
  }
}

TEST(Render, CameraInsideABoxSeesOnlyTheBackground) {
  Camera cam = front_camera();
  const std::vector<RenderItem> items{box({0.5f, 0.5f, 0.5f}, cam.eye, {0.9f, 0.9f, 0.1f})};
  Renderer renderer;
  Rgb8Image img, empty;
  renderer.render(items, cam, Lighting{}, img);
  renderer.render({}, cam, Lighting{}, empty);
  EXPECT_EQ(img.pixels, empty.pixels);  // every face is seen from behind and culled
}

TEST(Render, WristCameraLookingStraightDownAlongUpStillRenders) {
  Camera cam;
  cam.eye = {0.f, 0.f, 0.3f};
  cam.target = {0.f, 0.f, 0.f};
  cam.up = {0.f, 0.f, 1.f};  // parallel to the view direction
  Renderer renderer;
  Rgb8Image img;
  renderer.render(tabletop(Pattern::Checker, {0.7f, 0.5f, 0.3f}), cam, Lighting{}, img);
  Rgb8Image empty;
  renderer.render({}, cam, Lighting{}, empty);
  EXPECT_EQ(differing_pixels(img, empty), 64 * 64);
}

// A nearly orthographic camera on -Y: 5 m away with a 2 degree field of view.
struct Silhouette {
  Camera cam;
  float metres_per_pixel;
  Silhouette() {
    cam.eye = {0.f, -5.f, 0.f};
    cam.target = {0.f, 0.f, 0.f};
    cam.fov_y_deg = 2.f;
    cam.width = cam.height = 96;
    metres_per_pixel = 2.f * 5.f * std::tan(kPi / 180.f) / 96.f;
  }
  int pixels(const RenderItem& item) {
    Renderer renderer;
    Rgb8Image img, empty;
    renderer.render(std::span(&item, 1), cam, Lighting{}, img);
    renderer.render({}, cam, Lighting{}, empty);
    return differing_pixels(img, empty);
  }
};

RenderItem shape(Shape s, const Eigen::Vector3f& size, const Eigen::Isometry3f& pose) {
  RenderItem item;
  item.shape = s;
  item.size = size;
  item.pose = pose;
  item.material.color = {0.1f, 0.9f, 0.1f};
  return item;
}

TEST(Render, SilhouetteAreasMatchTheShapes) {
  Silhouette sil;
  const float px = sil.metres_per_pixel;
  const float r = 0.04f, hh = 0.03f;
  // Z-axis shapes stand upright in the image; a quarter turn about X points them at the camera.
  const Eigen::Isometry3f upright = Eigen::Isometry3f::Identity();
  Eigen::Isometry3f facing = Eigen::Isometry3f::Identity();
  facing.rotate(Eigen::AngleAxisf(kPi / 2, Eigen::Vector3f::UnitX()));
  Eigen::Isometry3f tilted = Eigen::Isometry3f::Identity();
  tilted.rotate(Eigen::AngleAxisf(0.3f, Eigen::Vector3f::UnitY()));
  struct Case {
    const char* name;
    RenderItem item;
    float expected_area_m2;
  };
  const Case cases[] = {
      {"sphere", shape(Shape::Sphere, {r, 0, 0}, upright), kPi * r * r},
      {"box", shape(Shape::Box, {0.05f, 0.02f, 0.03f}, upright), 4 * 0.05f * 0.03f},
      // Turned about the view axis, the box keeps its area.
      {"tilted box", shape(Shape::Box, {0.05f, 0.02f, 0.03f}, tilted), 4 * 0.05f * 0.03f},
      {"cylinder side", shape(Shape::Cylinder, {r, hh, 0}, upright), 2 * r * 2 * hh},
      {"cylinder end", shape(Shape::Cylinder, {r, hh, 0}, facing), kPi * r * r},
      {"capsule side", shape(Shape::Capsule, {r, hh, 0}, upright), 2 * r * 2 * hh + kPi * r * r},
      {"capsule end", shape(Shape::Capsule, {r, hh, 0}, facing), kPi * r * r},
  };
  for (const Case& c : cases) {
    const float expected_px = c.expected_area_m2 / (px * px);
    const int got = sil.pixels(c.item);
    EXPECT_NEAR(got, expected_px, 0.15f * expected_px) << c.name;
    EXPECT_GT(got, 100) << c.name;
  }
}

TEST(Render, SphereSilhouetteIsRoundAndCentred) {
  Silhouette sil;
  const RenderItem ball = shape(Shape::Sphere, {0.05f, 0, 0}, Eigen::Isometry3f::Identity());
  Renderer renderer;
  Rgb8Image img, empty;
  renderer.render(std::span(&ball, 1), sil.cam, Lighting{}, img);
  renderer.render({}, sil.cam, Lighting{}, empty);
  const float radius_px = 0.05f / sil.metres_per_pixel;
  double sx = 0, sy = 0;
  int n = 0;
  for (int y = 0; y < img.height; ++y)
    for (int x = 0; x < img.width; ++x) {
      const bool covered = img.at(x, y) != empty.at(x, y);
      const float d = std::hypot(x + 0.5f - 48.f, y + 0.5f - 48.f);
      if (d < 0.85f * radius_px) {
        EXPECT_TRUE(covered) << x << "," << y;
      }
      if (d > 1.1f * radius_px) {
        EXPECT_FALSE(covered) << x << "," << y;
      }
      if (covered) sx += x + 0.5, sy += y + 0.5, ++n;
    }
  ASSERT_GT(n, 0);
  EXPECT_NEAR(sx / n, 48.0, 0.5);
  EXPECT_NEAR(sy / n, 48.0, 0.5);
}

TEST(Render, ImageAxesFollowTheCamera) {
  // Camera on -Y with Z up: world +X is image right, world +Z is image top.
  const Lighting light = head_on_light();
  const std::vector<RenderItem> items{
      box({0.03f, 0.03f, 0.03f}, {0.3f, 0.f, 0.f}, {1.f, 0.f, 0.f}),
      box({0.03f, 0.03f, 0.03f}, {0.f, 0.f, 0.3f}, {0.f, 0.f, 1.f})};
  Renderer renderer;
  Rgb8Image img;
  renderer.render(items, front_camera(), light, img);
  // focal = 32 / tan(30 deg) = 55.4 px; 0.3 m at 1 m depth is 16.6 px from the centre.
  expect_pixel_near(img, 32 + 16, 32, (light.ambient + light.intensity) * Eigen::Vector3f(1, 0, 0));
  expect_pixel_near(img, 32, 32 - 17, (light.ambient + light.intensity) * Eigen::Vector3f(0, 0, 1));
}

TEST(Render, NonFinitePoseDrawsNothingAndSparesTheRest) {
  const Eigen::Vector3f red{0.6f, 0.1f, 0.1f};
  std::vector<RenderItem> items{box({0.1f, 0.1f, 0.1f}, {0.f, 0.f, 0.f}, red)};
  Renderer renderer;
  Rgb8Image clean, with_nan;
  renderer.render(items, front_camera(), head_on_light(), clean);
  RenderItem broken = box({0.1f, 0.1f, 0.1f}, {0.f, -0.5f, 0.f}, {0.f, 1.f, 0.f});
  broken.pose.translation().x() = std::numeric_limits<float>::quiet_NaN();
  items.insert(items.begin(), broken);
  items.push_back(broken);
  renderer.render(items, front_camera(), head_on_light(), with_nan);
  EXPECT_EQ(clean.pixels, with_nan.pixels);
}

TEST(Render, RejectsInvalidCamerasAndSizes) {
  Renderer renderer;
  Rgb8Image img;
  Camera cam;
  cam.width = 0;
  EXPECT_THROW(renderer.render({}, cam, Lighting{}, img), std::invalid_argument);
  cam = Camera{};
  cam.target = cam.eye;
  EXPECT_THROW(renderer.render({}, cam, Lighting{}, img), std::invalid_argument);
  cam = Camera{};
  cam.fov_y_deg = 180.f;
  EXPECT_THROW(renderer.render({}, cam, Lighting{}, img), std::invalid_argument);
  EXPECT_THROW(img.at(-1, 0), std::out_of_range);
  const RenderItem flat = box({0.1f, 0.f, 0.1f}, {0.f, 0.f, 0.f}, {1.f, 1.f, 1.f});
  EXPECT_THROW(renderer.render(std::span(&flat, 1), Camera{}, Lighting{}, img),
               std::invalid_argument);
}

TEST(Render, NonSquareImagesKeepSquarePixels) {
  Camera cam = front_camera();
  cam.width = 96;
  cam.height = 48;
  const std::vector<RenderItem> items{box({0.1f, 0.1f, 0.1f}, {0.f, 0.f, 0.f}, {0.5f, 0.5f, 0.5f})};
  Renderer renderer;
  Rgb8Image img, empty;
  renderer.render(items, cam, head_on_light(), img);
  renderer.render({}, cam, head_on_light(), empty);
  ASSERT_EQ(img.pixels.size(), 96u * 48u * 3u);
  // A 0.2 m square at 0.9 m: focal = 24 / tan(30 deg) = 41.6 px, side = 9.2 px.
  const float side = 0.2f * 41.57f / 0.9f;
  EXPECT_NEAR(differing_pixels(img, empty), side * side, 0.2f * side * side);
}

// ---- Meshes ------------------------------------------------------------------------------

TEST(RenderMesh, EveryShapeIsClosedWithOutwardWinding) {
  const std::pair<Shape, Eigen::Vector3f> shapes[] = {
      {Shape::Box, {0.1f, 0.2f, 0.3f}},
      {Shape::Sphere, {0.1f, 0, 0}},
      {Shape::Cylinder, {0.1f, 0.2f, 0}},
      {Shape::Capsule, {0.1f, 0.2f, 0}},
  };
  for (const auto& [s, size] : shapes) {
    const TriMesh mesh = tessellate(s, size);
    ASSERT_EQ(mesh.positions.size(), mesh.normals.size());
    ASSERT_FALSE(mesh.triangles.empty());
    // Directed edges keyed by quantized end points: a closed, consistently wound surface
    // has every edge once in each direction.
    auto key = [](const Eigen::Vector3f& p) {
      return std::make_tuple(std::lround(p.x() * 1e5f), std::lround(p.y() * 1e5f),
                             std::lround(p.z() * 1e5f));
    };
    std::map<std::pair<decltype(key(mesh.positions[0])), decltype(key(mesh.positions[0]))>, int>
        edges;
    for (const auto& t : mesh.triangles) {
      const Eigen::Vector3f& a = mesh.positions[t[0]];
      const Eigen::Vector3f& b = mesh.positions[t[1]];
      const Eigen::Vector3f& c = mesh.positions[t[2]];
      const Eigen::Vector3f n = (b - a).cross(c - a);
      EXPECT_GT(n.norm(), 0.f) << "degenerate triangle, shape " << static_cast<int>(s);
      EXPECT_GT(n.dot((a + b + c) / 3.f), 0.f) << "inward triangle, shape " << static_cast<int>(s);
      for (int k = 0; k < 3; ++k) {
        const Eigen::Vector3f& p = mesh.positions[t[k]];
        const Eigen::Vector3f& q = mesh.positions[t[(k + 1) % 3]];
        ++edges[{key(p), key(q)}];
        EXPECT_GT(mesh.normals[t[k]].dot(n), 0.f) << "normal against winding";
      }
    }
    for (const auto& [edge, count] : edges) {
      EXPECT_EQ(count, 1) << "shape " << static_cast<int>(s);
      const auto reverse = edges.find({edge.second, edge.first});
      ASSERT_NE(reverse, edges.end()) << "open edge, shape " << static_cast<int>(s);
      EXPECT_EQ(reverse->second, 1);
    }
    for (const auto& p : mesh.positions) {  // every vertex on the shape's surface bounds
      EXPECT_LE(std::abs(p.x()), size.x() + 1e-6f);
    }
  }
}

TEST(RenderMesh, RejectsNonPositiveSizes) {
  EXPECT_THROW(tessellate(Shape::Box, {0.1f, 0.f, 0.1f}), std::invalid_argument);
  EXPECT_THROW(tessellate(Shape::Sphere, {-1.f, 0.f, 0.f}), std::invalid_argument);
  EXPECT_THROW(tessellate(Shape::Cylinder, {0.1f, 0.f, 0.f}), std::invalid_argument);
  EXPECT_NO_THROW(tessellate(Shape::Capsule, {0.1f, 0.f, 0.f}));  // a capsule may be a ball
}

}  // namespace
}  // namespace qualm::sim
