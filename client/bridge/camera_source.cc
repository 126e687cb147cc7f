#include "client/bridge/camera_source.h"

#include <algorithm>
#include <cmath>
#include <string>

namespace traceflow::bridge {

Status SyntheticCamera::Capture(Image* image) {
  if (height_ < 1 || width_ < 1) return Status::InvalidArgument("synthetic camera: size must be >= 1");
  image->height = height_;
  image->width = width_;
  image->channels = 3;
  image->pixels.resize(static_cast<std::size_t>(height_) * width_ * 3);
  std::uint8_t* p = image->pixels.data();
  for (int y = 0; y < height_; ++y) {
    for (int x = 0; x < width_; ++x) {
      for (int c = 0; c < 3; ++c) *p++ = static_cast<std::uint8_t>((x + 2 * y + 40 * c + 3 * frame_) & 0xff);
    }
  }
  ++frame_;
  return Status::Ok();
}

Status ResizeWithPad(const Image& src, int height, int width, Image* dst) {
  if (height < 1 || width < 1) return Status::InvalidArgument("resize: target size must be >= 1");
  if (src.height < 1 || src.width < 1 || src.channels < 1 ||
      src.pixels.size() != static_cast<std::size_t>(src.height) * src.width * src.channels) {
    return Status::InvalidArgument("resize: the source image is empty or its size does not match its pixels");
  }
  // As openpi: ratio = max(w / W, h / H); the content is (h / ratio) × (w / ratio), centred.
  const double ratio = std::max(static_cast<double>(src.width) / width, static_cast<double>(src.height) / height);
  const int rh = std::clamp(static_cast<int>(src.height / ratio), 1, height);
  const int rw = std::clamp(static_cast<int>(src.width / ratio), 1, width);
  const int top = (height - rh) / 2;
  const int left = (width - rw) / 2;
  const int ch = src.channels;
  dst->height = height;
  dst->width = width;
  dst->channels = ch;
  dst->pixels.assign(static_cast<std::size_t>(height) * width * ch, 0);
  const double sy = static_cast<double>(src.height) / rh;
  const double sx = static_cast<double>(src.width) / rw;
  for (int y = 0; y < rh; ++y) {
    // Pixel centres, as PIL's bilinear filter at scale factors near 1.
    const double fy = std::clamp((y + 0.5) * sy - 0.5, 0.0, static_cast<double>(src.height - 1));
    const int y0 = static_cast<int>(fy);
    const int y1 = std::min(y0 + 1, src.height - 1);
    const double wy = fy - y0;
    for (int x = 0; x < rw; ++x) {
      const double fx = std::clamp((x + 0.5) * sx - 0.5, 0.0, static_cast<double>(src.width - 1));
      const int x0 = static_cast<int>(fx);
      const int x1 = std::min(x0 + 1, src.width - 1);
      const double wx = fx - x0;
      std::uint8_t* out = &dst->pixels[(static_cast<std::size_t>(top + y) * width + (left + x)) * ch];
      for (int c = 0; c < ch; ++c) {
        auto at = [&](int yy, int xx) {
          return static_cast<double>(src.pixels[(static_cast<std::size_t>(yy) * src.width + xx) * ch + c]);
        };
        const double v = (1 - wy) * ((1 - wx) * at(y0, x0) + wx * at(y0, x1)) + wy * ((1 - wx) * at(y1, x0) + wx * at(y1, x1));
        out[c] = static_cast<std::uint8_t>(std::clamp(std::lround(v), 0L, 255L));
      }
    }
  }
  return Status::Ok();
}

namespace {

std::uint8_t Clamp8(int v) { return static_cast<std::uint8_t>(std::clamp(v, 0, 255)); }

Status CheckFrame(std::size_t bytes, int width, int height, int bytes_per_line, int min_line, const char* what) {
  if (width < 1 || height < 1) return Status::InvalidArgument(std::string(what) + ": frame size must be >= 1");
  if (bytes_per_line < min_line) {
    return Status::InvalidArgument(std::string(what) + ": bytes_per_line " + std::to_string(bytes_per_line) +
                                   " is less than a row (" + std::to_string(min_line) + ")");
  }
  // The last row needs only its pixels, not the padding after them.
  const std::size_t need = static_cast<std::size_t>(height - 1) * static_cast<std::size_t>(bytes_per_line) +
                           static_cast<std::size_t>(min_line);
  if (bytes < need) {
    return Status::InvalidArgument(std::string(what) + ": " + std::to_string(bytes) + " bytes, a " +
                                   std::to_string(width) + "x" + std::to_string(height) + " frame needs " +
                                   std::to_string(need));
  }
  return Status::Ok();
}

}  // namespace

Status YuyvToRgb(const std::uint8_t* data, std::size_t bytes, int width, int height, int bytes_per_line, Image* rgb) {
  if (width % 2 != 0) return Status::InvalidArgument("yuyv: the width must be even");
  if (data == nullptr) return Status::InvalidArgument("yuyv: no data");
  TF_RETURN_IF_ERROR(CheckFrame(bytes, width, height, bytes_per_line, 2 * width, "yuyv"));
  rgb->height = height;
  rgb->width = width;
  rgb->channels = 3;
  rgb->pixels.resize(static_cast<std::size_t>(height) * width * 3);
  std::uint8_t* out = rgb->pixels.data();
  for (int y = 0; y < height; ++y) {
    const std::uint8_t* row = data + static_cast<std::size_t>(y) * bytes_per_line;
    for (int x = 0; x < width; x += 2) {
      const int y0 = row[2 * x] - 16, u = row[2 * x + 1] - 128, y1 = row[2 * x + 2] - 16, v = row[2 * x + 3] - 128;
      // BT.601 limited range, fixed point (x256): R = 1.164 Y + 1.596 V, G = 1.164 Y − 0.392 U
      // − 0.813 V, B = 1.164 Y + 2.017 U.
      for (int yy : {y0, y1}) {
        const int c = 298 * yy + 128;
        *out++ = Clamp8((c + 409 * v) >> 8);
        *out++ = Clamp8((c - 100 * u - 208 * v) >> 8);
        *out++ = Clamp8((c + 516 * u) >> 8);
      }
    }
  }
  return Status::Ok();
}

Status PackedRgbToImage(const std::uint8_t* data, std::size_t bytes, int width, int height, int bytes_per_line,
                        Image* rgb) {
  if (data == nullptr) return Status::InvalidArgument("rgb24: no data");
  TF_RETURN_IF_ERROR(CheckFrame(bytes, width, height, bytes_per_line, 3 * width, "rgb24"));
  rgb->height = height;
  rgb->width = width;
  rgb->channels = 3;
  rgb->pixels.resize(static_cast<std::size_t>(height) * width * 3);
  for (int y = 0; y < height; ++y) {
    const std::uint8_t* row = data + static_cast<std::size_t>(y) * bytes_per_line;
    std::copy(row, row + 3 * width, rgb->pixels.begin() + static_cast<std::ptrdiff_t>(y) * width * 3);
  }
  return Status::Ok();
}

CameraObservation::CameraObservation(EpisodeTask* inner, std::vector<std::pair<std::string, CameraSource*>> cameras,
                                     int height, int width)
    : inner_(inner), cameras_(std::move(cameras)), height_(height), width_(width) {}

Status CameraObservation::Fill(const ArmState& arm, Observation* observation) {
  TF_RETURN_IF_ERROR(inner_->Fill(arm, observation));
  for (auto& [key, camera] : cameras_) {
    Status s = camera->Capture(&frame_);
    if (s.ok()) s = ResizeWithPad(frame_, height_, width_, &sized_);
    if (!s.ok()) return s.WithContext("camera " + key);
    ObservationArray& a = observation->Array(key, ObservationArray::Dtype::kUint8, {height_, width_, 3});
    a.u8.assign(sized_.pixels.begin(), sized_.pixels.end());  // same size every frame: no allocation
  }
  return Status::Ok();
}

}  // namespace traceflow::bridge
