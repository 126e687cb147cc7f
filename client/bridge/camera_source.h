// Cameras for the bridge's observations (docs/bridge.md). openpi's clients send images as
// uint8 H × W × 3 arrays, resized with padding to the policy's input size (openpi-client's
// image_tools.resize_with_pad: keep the aspect ratio, resize, centre, pad with zeros);
// ResizeWithPad does the same here (bilinear at pixel centres, without PIL's antialiasing when
// shrinking a lot). SyntheticCamera makes deterministic frames for tests.
// A V4L2 backend is not written yet, and traceflow-bridge does not send images yet.
//
// Thread safety: a CameraSource is used by one thread; ResizeWithPad is pure.
#pragma once

#include <cstdint>
#include <vector>

#include "common/status.h"

namespace traceflow::bridge {

struct Image {
  int height = 0;
  int width = 0;
  int channels = 3;
  std::vector<std::uint8_t> pixels;  // height × width × channels, row-major (HWC)
};

class CameraSource {
 public:
  virtual ~CameraSource() = default;
  // Writes the latest frame into *image (its buffer is reused). UNAVAILABLE without a frame.
  virtual Status Capture(Image* image) = 0;
};

// Frames of a moving gradient: pixel (y, x, c) of frame k = (x + 2y + 40c + 3k) mod 256.
class SyntheticCamera : public CameraSource {
 public:
  SyntheticCamera(int height, int width) : height_(height), width_(width) {}
  Status Capture(Image* image) override;
  // Frames captured so far.
  std::int64_t frames() const { return frame_; }

 private:
  int height_;
  int width_;
  std::int64_t frame_ = 0;
};

// Resizes `src` to fit height × width keeping its aspect ratio (bilinear) and pads it,
// centred, with zeros. INVALID_ARGUMENT for empty or inconsistent images or sizes < 1.
Status ResizeWithPad(const Image& src, int height, int width, Image* dst);

}  // namespace traceflow::bridge
