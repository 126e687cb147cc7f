#include "client/bridge/camera_source.h"

#include <gtest/gtest.h>

#include <chrono>
#include <cstdlib>
#include <thread>
#include <vector>

#include "client/bridge/packing_scene.h"
#include "client/bridge/sim_arm.h"

namespace traceflow::bridge {
namespace {

Image Uniform(int h, int w, std::uint8_t v) {
  Image img;
  img.height = h;
  img.width = w;
  img.pixels.assign(static_cast<std::size_t>(h) * w * 3, v);
  return img;
}

std::uint8_t Pixel(const Image& img, int y, int x, int c) {
  return img.pixels[(static_cast<std::size_t>(y) * img.width + x) * 3 + c];
}

TEST(ResizeWithPad, KeepsTheAspectRatioAndPadsCentredWithZeros) {
  Image out;
  ASSERT_TRUE(ResizeWithPad(Uniform(100, 200, 90), 224, 224, &out).ok());
  EXPECT_EQ(out.height, 224);
  EXPECT_EQ(out.width, 224);
  ASSERT_EQ(out.pixels.size(), 224u * 224u * 3u);
  // 100 × 200 → content 112 × 224, rows 56 … 167; the rest is zero.
  EXPECT_EQ(Pixel(out, 55, 100, 0), 0);
  EXPECT_EQ(Pixel(out, 56, 0, 0), 90);
  EXPECT_EQ(Pixel(out, 167, 223, 2), 90);
  EXPECT_EQ(Pixel(out, 168, 100, 1), 0);
  // A tall image pads the sides.
  ASSERT_TRUE(ResizeWithPad(Uniform(200, 100, 7), 100, 100, &out).ok());
  EXPECT_EQ(Pixel(out, 50, 24, 0), 0);
  EXPECT_EQ(Pixel(out, 50, 25, 0), 7);
  EXPECT_EQ(Pixel(out, 50, 74, 0), 7);
  EXPECT_EQ(Pixel(out, 50, 75, 0), 0);
}

TEST(ResizeWithPad, SameSizeIsTheIdentityAndHalvingAveragesNeighbours) {
  SyntheticCamera camera(8, 6);
  Image frame, out;
  ASSERT_TRUE(camera.Capture(&frame).ok());
  ASSERT_TRUE(ResizeWithPad(frame, 8, 6, &out).ok());
  EXPECT_EQ(out.pixels, frame.pixels);
  // A 2 × 2 checker of 0 / 200 halves to the mean of each pair (bilinear at the centres).
  Image checker = Uniform(2, 2, 0);
  checker.pixels[3 * 1] = 200;  // (0, 1)
  checker.pixels[3 * 2] = 200;  // (1, 0)
  ASSERT_TRUE(ResizeWithPad(checker, 1, 1, &out).ok());
  EXPECT_EQ(Pixel(out, 0, 0, 0), 100);
}

TEST(ResizeWithPad, RefusesBadSizes) {
  Image out;
  EXPECT_EQ(ResizeWithPad(Uniform(4, 4, 1), 0, 4, &out).code(), StatusCode::kInvalidArgument);
  Image broken = Uniform(4, 4, 1);
  broken.pixels.pop_back();
  EXPECT_EQ(ResizeWithPad(broken, 4, 4, &out).code(), StatusCode::kInvalidArgument);
}

TEST(SyntheticCamera, FramesAreDeterministicAndMove) {
  SyntheticCamera a(4, 5), b(4, 5);
  Image fa, fb, next;
  ASSERT_TRUE(a.Capture(&fa).ok());
  ASSERT_TRUE(b.Capture(&fb).ok());
  EXPECT_EQ(fa.pixels, fb.pixels);
  EXPECT_EQ(Pixel(fa, 1, 2, 1), (2 + 2 + 40) & 0xff);
  ASSERT_TRUE(a.Capture(&next).ok());
  EXPECT_NE(next.pixels, fa.pixels);
  EXPECT_EQ(a.frames(), 2);
}

// YUYV → RGB, BT.601 limited range: black and white at Y 16 / 235, grey for U = V = 128,
// and the standard colour bars' YUV values back to their RGB within rounding.
TEST(YuyvToRgb, ConvertsKnownColoursAndHonoursTheRowStride) {
  // 4 × 2 frame, rows padded to 12 bytes (8 used): row 0 = black, white; row 1 = red, blue.
  const int stride = 12;
  std::vector<std::uint8_t> f(2 * stride, 0xEE);  // padding bytes must be ignored
  const std::uint8_t row0[8] = {16, 128, 16, 128, 235, 128, 235, 128};
  const std::uint8_t row1[8] = {81, 90, 81, 240, 41, 240, 41, 110};  // pairs share U/V: red pair, blue pair
  std::copy(row0, row0 + 8, f.begin());
  std::copy(row1, row1 + 8, f.begin() + stride);
  Image rgb;
  ASSERT_TRUE(YuyvToRgb(f.data(), f.size(), 4, 2, stride, &rgb).ok());
  ASSERT_EQ(rgb.height, 2);
  ASSERT_EQ(rgb.width, 4);
  ASSERT_EQ(rgb.pixels.size(), 4u * 2u * 3u);
  for (int c = 0; c < 3; ++c) {
    EXPECT_EQ(Pixel(rgb, 0, 0, c), 0);
    EXPECT_EQ(Pixel(rgb, 0, 1, c), 0);
    EXPECT_EQ(Pixel(rgb, 0, 2, c), 255);
    EXPECT_EQ(Pixel(rgb, 0, 3, c), 255);
  }
  // Red (R 255, G 0, B 0) is Y 81, U 90, V 240 in BT.601 limited range.
  EXPECT_NEAR(Pixel(rgb, 1, 0, 0), 255, 2);
  EXPECT_NEAR(Pixel(rgb, 1, 0, 1), 0, 2);
  EXPECT_NEAR(Pixel(rgb, 1, 1, 2), 0, 2);
  // Blue (0, 0, 255) is Y 41, U 240, V 110.
  EXPECT_NEAR(Pixel(rgb, 1, 2, 0), 0, 2);
  EXPECT_NEAR(Pixel(rgb, 1, 3, 1), 0, 2);
  EXPECT_NEAR(Pixel(rgb, 1, 3, 2), 255, 2);
}

TEST(YuyvToRgb, RefusesOddWidthsShortBuffersAndShortStrides) {
  std::vector<std::uint8_t> f(64, 128);
  Image rgb;
  EXPECT_EQ(YuyvToRgb(f.data(), f.size(), 3, 2, 8, &rgb).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(YuyvToRgb(f.data(), 15, 4, 2, 8, &rgb).code(), StatusCode::kInvalidArgument);  // needs 16
  EXPECT_EQ(YuyvToRgb(f.data(), f.size(), 4, 2, 6, &rgb).code(), StatusCode::kInvalidArgument);
  EXPECT_EQ(YuyvToRgb(nullptr, 0, 4, 2, 8, &rgb).code(), StatusCode::kInvalidArgument);
  EXPECT_TRUE(YuyvToRgb(f.data(), 16, 4, 2, 8, &rgb).ok());
  EXPECT_EQ(PackedRgbToImage(f.data(), 23, 4, 2, 12, &rgb).code(), StatusCode::kInvalidArgument);  // needs 24
  ASSERT_TRUE(PackedRgbToImage(f.data(), 24, 4, 2, 12, &rgb).ok());
  EXPECT_EQ(rgb.pixels.size(), 24u);
}

// A task with no observation of its own, for CameraObservation.
class EmptyTask : public EpisodeTask {
 public:
  Status Fill(const ArmState&, Observation* o) override {
    o->SetString("prompt", "look");
    return Status::Ok();
  }
  Status AfterTick(const ArmState&, bool) override { return Status::Ok(); }
  bool done() const override { return false; }
};

// What openpi's clients send: uint8 [224, 224, 3] under each camera's key, resized with
// padding (a 480 × 640 frame: content rows 28 … 195, zero bars above and below).
TEST(CameraObservation, AddsResizedWithPadUint8ImagesUnderTheirKeys) {
  EmptyTask inner;
  SyntheticCamera wide(480, 640), square(100, 100);
  CameraObservation task(&inner, {{"observation/image", &wide}, {"observation/wrist_image", &square}});
  Observation o;
  ASSERT_TRUE(task.Fill(ArmState{}, &o).ok());
  ASSERT_EQ(o.arrays.size(), 2u);
  for (const ObservationArray& a : o.arrays) {
    EXPECT_EQ(a.dtype, ObservationArray::Dtype::kUint8) << a.key;
    EXPECT_EQ(a.shape, (std::vector<std::int64_t>{224, 224, 3})) << a.key;
    EXPECT_EQ(a.u8.size(), 224u * 224u * 3u);
  }
  const ObservationArray* image = o.Find("observation/image");
  ASSERT_NE(image, nullptr);
  Image as_image;
  as_image.height = as_image.width = 224;
  as_image.pixels = image->u8;
  Image expected_frame, expected;
  SyntheticCamera again(480, 640);
  ASSERT_TRUE(again.Capture(&expected_frame).ok());
  ASSERT_TRUE(ResizeWithPad(expected_frame, 224, 224, &expected).ok());
  EXPECT_EQ(image->u8, expected.pixels);
  for (int c = 0; c < 3; ++c) {
    EXPECT_EQ(Pixel(as_image, 27, 112, c), 0);
    EXPECT_EQ(Pixel(as_image, 196, 112, c), 0);
  }
  EXPECT_NE(Pixel(as_image, 100, 112, 0) + Pixel(as_image, 100, 112, 1) + Pixel(as_image, 100, 112, 2), 0);
  // A second fill reuses the arrays (same keys, next frame).
  const std::vector<std::uint8_t> first = image->u8;
  ASSERT_TRUE(task.Fill(ArmState{}, &o).ok());
  EXPECT_EQ(o.arrays.size(), 2u);
  EXPECT_NE(o.Find("observation/image")->u8, first);
}

TEST(CameraObservation, ACameraWithoutAFrameFailsTheFill) {
  EmptyTask inner;
  SyntheticCamera broken(0, 0);
  CameraObservation task(&inner, {{"observation/image", &broken}});
  Observation o;
  const Status s = task.Fill(ArmState{}, &o);
  EXPECT_EQ(s.code(), StatusCode::kInvalidArgument);
  EXPECT_NE(s.message().find("observation/image"), std::string::npos) << s.message();
}

// The scene camera draws what the scene holds: the layout decides where the fruits are, and
// the gripper follows the arm.
TEST(PackingSceneCamera, FramesDependOnTheScene) {
  const mock::PackingTaskConfig task;
  auto sim = SimArm::Create(PackingScene::ArmConfig(task));
  ASSERT_TRUE(sim.ok());
  PackingScene scene(sim->get(), task);
  PackingSceneCamera camera(&scene, 240, 320);
  Image before_reset;
  EXPECT_EQ(camera.Capture(&before_reset).code(), StatusCode::kUnavailable);
  ASSERT_TRUE(scene.Reset(1).ok());
  Image a, b, c;
  ASSERT_TRUE(camera.Capture(&a).ok());
  ASSERT_EQ(a.height, 240);
  ASSERT_EQ(a.width, 320);
  ASSERT_TRUE(scene.Reset(2).ok());
  ASSERT_TRUE(camera.Capture(&b).ok());
  EXPECT_NE(a.pixels, b.pixels) << "another layout, another picture";
  // Fruit 0 is red at its position; the box is blue at its centre.
  const mock::Observation o = scene.env()->Observe();
  auto at = [&](const Image& img, const mock::Vec2& p, int ch) {
    const int x = static_cast<int>(160 + p.x * 120), y = static_cast<int>(120 - p.y * 120);
    return Pixel(img, y, x, ch);
  };
  if (o.held != 0) {
    EXPECT_GT(at(b, o.fruit[0], 0), 200);
    EXPECT_LT(at(b, o.fruit[0], 2), 100);
  }
  EXPECT_GT(at(b, o.box, 2), 150);
  // Moving the arm moves the gripper's ring.
  JointCommand move;
  move.position[0] = static_cast<float>(o.ee.x + 0.05);
  move.position[1] = static_cast<float>(o.ee.y);
  ASSERT_TRUE((*sim)->SendCommand(move).ok());
  std::this_thread::sleep_for(std::chrono::milliseconds(60));
  ArmState st;
  ASSERT_TRUE((*sim)->ReadState(&st).ok());
  ASSERT_TRUE(scene.AfterTick(st, true).ok());
  ASSERT_TRUE(camera.Capture(&c).ok());
  EXPECT_NE(b.pixels, c.pixels);
}

}  // namespace
}  // namespace traceflow::bridge
