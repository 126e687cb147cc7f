// V4l2Camera: a real camera through Video4Linux2 (linux/videodev2.h, no library), for the
// bridge's observations (docs/bridge.md, "Cameras"). It opens a capture device, asks for
// YUYV (else RGB24) at the requested size, streams with memory-mapped buffers, and Capture
// returns the newest frame without waiting: it dequeues every frame that is ready (a control
// loop wants the latest image, not a queue of old ones), converts it with YuyvToRgb /
// PackedRgbToImage (camera_source.h) and requeues the buffers. Built only with
// -DTRACEFLOW_WITH_V4L2=ON (the default where the header exists); untested without a device
// here: the conversions are unit-tested, the device path is not.
//
// Thread safety: one thread per camera.
#pragma once

#include <cstdint>
#include <memory>
#include <string>

#include "client/bridge/camera_source.h"
#include "common/status.h"

namespace traceflow::bridge {

struct V4l2CameraConfig {
  std::string device = "/dev/video0";
  int width = 640;   // asked for; the driver may choose another size (see width())
  int height = 480;
  int buffers = 4;   // memory-mapped capture buffers
};

class V4l2Camera : public CameraSource {
 public:
  // Opens and starts streaming. NOT_FOUND for a missing device, FAILED_PRECONDITION for one
  // that cannot capture or offers neither YUYV nor RGB24, INTERNAL for a failing ioctl.
  static Result<std::unique_ptr<V4l2Camera>> Open(const V4l2CameraConfig& config);
  ~V4l2Camera() override;
  V4l2Camera(const V4l2Camera&) = delete;
  V4l2Camera& operator=(const V4l2Camera&) = delete;

  // The newest frame (RGB). UNAVAILABLE until the first frame arrived; afterwards, with no
  // new frame ready, the previous one again. Never blocks.
  Status Capture(Image* image) override;
  int width() const;
  int height() const;

 private:
  struct Impl;
  explicit V4l2Camera(std::unique_ptr<Impl> impl);
  std::unique_ptr<Impl> impl_;
};

}  // namespace traceflow::bridge
