#include "client/bridge/camera_source.h"

#include <algorithm>
#include <cmath>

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

}  // namespace traceflow::bridge
