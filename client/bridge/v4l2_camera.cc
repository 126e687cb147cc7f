#include "client/bridge/v4l2_camera.h"

#include <fcntl.h>
#include <linux/videodev2.h>
#include <sys/ioctl.h>
#include <sys/mman.h>
#include <unistd.h>

#include <cerrno>
#include <algorithm>
#include <cstring>
#include <vector>

namespace traceflow::bridge {
namespace {

// ioctl, repeated when a signal interrupts it.
int Xioctl(int fd, unsigned long request, void* arg) {
  int r;
  do {
    r = ::ioctl(fd, request, arg);
  } while (r == -1 && errno == EINTR);
  return r;
}

Status IoctlError(const std::string& device, const char* what) {
  return Status::Internal("v4l2 " + device + ": " + what + ": " + std::strerror(errno));
}

}  // namespace

struct V4l2Camera::Impl {
  std::string device;
  int fd = -1;
  std::uint32_t pixel_format = 0;
  int width = 0;
  int height = 0;
  int bytes_per_line = 0;
  struct Buffer {
    void* start = MAP_FAILED;
    std::size_t length = 0;
  };
  std::vector<Buffer> buffers;
  bool streaming = false;
  Image last;  // the newest converted frame (a partly converted one is never kept: see Capture)
  bool have_frame = false;

  ~Impl() {
    if (streaming) {
      v4l2_buf_type type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
      (void)Xioctl(fd, VIDIOC_STREAMOFF, &type);
    }
    for (Buffer& b : buffers) {
      if (b.start != MAP_FAILED) ::munmap(b.start, b.length);
    }
    if (fd >= 0) ::close(fd);
  }
};

V4l2Camera::V4l2Camera(std::unique_ptr<Impl> impl) : impl_(std::move(impl)) {}
V4l2Camera::~V4l2Camera() = default;
int V4l2Camera::width() const { return impl_->width; }
int V4l2Camera::height() const { return impl_->height; }

Result<std::unique_ptr<V4l2Camera>> V4l2Camera::Open(const V4l2CameraConfig& config) {
  if (config.width < 2 || config.height < 1 || config.buffers < 2) {
    return Status::InvalidArgument("v4l2: width >= 2, height >= 1 and buffers >= 2 are needed");
  }
  auto impl = std::make_unique<Impl>();
  impl->device = config.device;
  impl->fd = ::open(config.device.c_str(), O_RDWR | O_NONBLOCK | O_CLOEXEC);
  if (impl->fd < 0) {
    const std::string why = std::strerror(errno);
    if (errno == ENOENT) return Status::NotFound("v4l2: no device " + config.device);
    return Status::FailedPrecondition("v4l2: cannot open " + config.device + ": " + why);
  }
  v4l2_capability cap{};
  if (Xioctl(impl->fd, VIDIOC_QUERYCAP, &cap) < 0) return IoctlError(config.device, "VIDIOC_QUERYCAP (not a V4L2 device?)");
  const std::uint32_t caps = (cap.capabilities & V4L2_CAP_DEVICE_CAPS) != 0 ? cap.device_caps : cap.capabilities;
  if ((caps & V4L2_CAP_VIDEO_CAPTURE) == 0 || (caps & V4L2_CAP_STREAMING) == 0) {
    return Status::FailedPrecondition("v4l2: " + config.device + " cannot stream video capture");
  }
  // YUYV first (every UVC camera has it, uncompressed), RGB24 second. MJPEG would need a
  // JPEG decoder: not taken.
  v4l2_format fmt{};
  bool set = false;
  for (std::uint32_t want : {static_cast<std::uint32_t>(V4L2_PIX_FMT_YUYV), static_cast<std::uint32_t>(V4L2_PIX_FMT_RGB24)}) {
    fmt = v4l2_format{};
    fmt.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    fmt.fmt.pix.width = static_cast<std::uint32_t>(config.width);
    fmt.fmt.pix.height = static_cast<std::uint32_t>(config.height);
    fmt.fmt.pix.pixelformat = want;
    fmt.fmt.pix.field = V4L2_FIELD_NONE;
    if (Xioctl(impl->fd, VIDIOC_S_FMT, &fmt) == 0 && fmt.fmt.pix.pixelformat == want) {
      set = true;
      break;
    }
  }
  if (!set) return Status::FailedPrecondition("v4l2: " + config.device + " offers neither YUYV nor RGB24");
  impl->pixel_format = fmt.fmt.pix.pixelformat;
  impl->width = static_cast<int>(fmt.fmt.pix.width);
  impl->height = static_cast<int>(fmt.fmt.pix.height);
  impl->bytes_per_line = static_cast<int>(fmt.fmt.pix.bytesperline);
  const int min_line = impl->pixel_format == V4L2_PIX_FMT_YUYV ? 2 * impl->width : 3 * impl->width;
  if (impl->bytes_per_line < min_line) impl->bytes_per_line = min_line;  // drivers may leave it 0

  v4l2_requestbuffers req{};
  req.count = static_cast<std::uint32_t>(config.buffers);
  req.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
  req.memory = V4L2_MEMORY_MMAP;
  if (Xioctl(impl->fd, VIDIOC_REQBUFS, &req) < 0) return IoctlError(config.device, "VIDIOC_REQBUFS");
  if (req.count < 2) return Status::FailedPrecondition("v4l2: " + config.device + " gave fewer than 2 buffers");
  impl->buffers.resize(req.count);
  for (std::uint32_t i = 0; i < req.count; ++i) {
    v4l2_buffer buf{};
    buf.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    buf.memory = V4L2_MEMORY_MMAP;
    buf.index = i;
    if (Xioctl(impl->fd, VIDIOC_QUERYBUF, &buf) < 0) return IoctlError(config.device, "VIDIOC_QUERYBUF");
    impl->buffers[i].length = buf.length;
    impl->buffers[i].start = ::mmap(nullptr, buf.length, PROT_READ | PROT_WRITE, MAP_SHARED, impl->fd, buf.m.offset);
    if (impl->buffers[i].start == MAP_FAILED) return IoctlError(config.device, "mmap");
    if (Xioctl(impl->fd, VIDIOC_QBUF, &buf) < 0) return IoctlError(config.device, "VIDIOC_QBUF");
  }
  v4l2_buf_type type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
  if (Xioctl(impl->fd, VIDIOC_STREAMON, &type) < 0) return IoctlError(config.device, "VIDIOC_STREAMON");
  impl->streaming = true;
  return std::unique_ptr<V4l2Camera>(new V4l2Camera(std::move(impl)));
}

Status V4l2Camera::Capture(Image* image) {
  Impl& m = *impl_;
  // Take every frame that is ready, keep the newest (O_NONBLOCK: EAGAIN when none).
  while (true) {
    v4l2_buffer buf{};
    buf.type = V4L2_BUF_TYPE_VIDEO_CAPTURE;
    buf.memory = V4L2_MEMORY_MMAP;
    if (Xioctl(m.fd, VIDIOC_DQBUF, &buf) < 0) {
      if (errno == EAGAIN) break;
      return IoctlError(m.device, "VIDIOC_DQBUF");
    }
    // A short or flagged frame is skipped (the previous frame stays the newest).
    if (buf.index < m.buffers.size() && (buf.flags & V4L2_BUF_FLAG_ERROR) == 0) {
      const auto* data = static_cast<const std::uint8_t*>(m.buffers[buf.index].start);
      const std::size_t bytes = std::min<std::size_t>(buf.bytesused, m.buffers[buf.index].length);
      const Status converted = m.pixel_format == V4L2_PIX_FMT_YUYV
                                   ? YuyvToRgb(data, bytes, m.width, m.height, m.bytes_per_line, &m.last)
                                   : PackedRgbToImage(data, bytes, m.width, m.height, m.bytes_per_line, &m.last);
      if (converted.ok()) m.have_frame = true;
    }
    if (Xioctl(m.fd, VIDIOC_QBUF, &buf) < 0) return IoctlError(m.device, "VIDIOC_QBUF");
  }
  if (!m.have_frame) return Status::Unavailable("v4l2 " + m.device + ": no frame yet");
  image->height = m.last.height;
  image->width = m.last.width;
  image->channels = 3;
  image->pixels.assign(m.last.pixels.begin(), m.last.pixels.end());
  return Status::Ok();
}

}  // namespace traceflow::bridge
