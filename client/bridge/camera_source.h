// Cameras for the bridge's observations (docs/bridge.md). openpi's clients send images as
// uint8 H × W × 3 arrays, resized with padding to the policy's input size (openpi-client's
// image_tools.resize_with_pad: keep the aspect ratio, resize, centre, pad with zeros);
// ResizeWithPad does the same here (bilinear at pixel centres, without PIL's antialiasing when
// shrinking a lot). SyntheticCamera makes deterministic frames for tests; a real camera is
// V4l2Camera (v4l2_camera.h, built with -DTRACEFLOW_WITH_V4L2=ON), whose pixel formats are
// converted here (YuyvToRgb, pure). CameraObservation puts cameras' frames into a task's
// observations under the keys the served policy expects.
//
// Thread safety: a CameraSource is used by one thread; ResizeWithPad and YuyvToRgb are pure.
#pragma once

#include <cstddef>
#include <cstdint>
#include <string>
#include <utility>
#include <vector>

#include "client/bridge/observation.h"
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

// Converts a YUYV 4:2:2 frame (V4L2_PIX_FMT_YUYV: Y0 U Y1 V per pixel pair, `bytes_per_line`
// bytes per row, ≥ 2·width) to RGB, ITU-R BT.601 limited range (Y 16..235, as UVC webcams
// send it; what libv4l and ffmpeg do). INVALID_ARGUMENT for an odd width, sizes < 1 or a
// buffer shorter than height · bytes_per_line.
Status YuyvToRgb(const std::uint8_t* data, std::size_t bytes, int width, int height, int bytes_per_line, Image* rgb);

// Copies an RGB frame (V4L2_PIX_FMT_RGB24 with `bytes_per_line` bytes per row) into `rgb`.
Status PackedRgbToImage(const std::uint8_t* data, std::size_t bytes, int width, int height, int bytes_per_line,
                        Image* rgb);

// An EpisodeTask that adds camera images to another task's observations, as openpi's clients
// send them: each camera's frame resized with padding to height × width (openpi: 224 × 224)
// as a uint8 [height, width, 3] array under its key (e.g. "observation/image" and
// "observation/wrist_image", the LIBERO example's keys; docs/bridge.md, "Cameras"). A camera
// without a frame fails Fill with its error (the loop then does not send that request).
class CameraObservation : public EpisodeTask {
 public:
  // `inner` and the cameras must outlive this task.
  CameraObservation(EpisodeTask* inner, std::vector<std::pair<std::string, CameraSource*>> cameras, int height = 224,
                    int width = 224);
  Status Fill(const ArmState& arm, Observation* observation) override;
  Status AfterTick(const ArmState& arm, bool row_sent) override { return inner_->AfterTick(arm, row_sent); }
  bool done() const override { return inner_->done(); }

 private:
  EpisodeTask* inner_;
  std::vector<std::pair<std::string, CameraSource*>> cameras_;
  int height_;
  int width_;
  Image frame_;   // reused: the camera's frame
  Image sized_;   // reused: resized with padding
};

}  // namespace traceflow::bridge
