#include "client/bridge/camera_source.h"

#include <gtest/gtest.h>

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

}  // namespace
}  // namespace traceflow::bridge
