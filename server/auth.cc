#include "server/auth.h"

#include <fcntl.h>
#include <sys/stat.h>
#include <unistd.h>

#include <cerrno>
#include <chrono>
#include <cstring>
#include <fstream>
#include <set>
#include <sstream>

#include <spdlog/spdlog.h>

namespace traceflow::server {
namespace {

constexpr const char* kZapEndpoint = "inproc://zeromq.zap.01";

std::string_view Trim(std::string_view s) {
  const auto first = s.find_first_not_of(" \t\r\n");
  if (first == std::string_view::npos) return {};
  const auto last = s.find_last_not_of(" \t\r\n");
  return s.substr(first, last - first + 1);
}

// Decodes a Z85 key into 32 bytes; nullopt if it is not one.
std::optional<std::string> DecodeZ85Key(std::string_view key) {
  if (key.size() != 40) return std::nullopt;
  const std::string text(key);  // zmq_z85_decode needs a terminated string
  std::string out(32, '\0');
  if (zmq_z85_decode(reinterpret_cast<std::uint8_t*>(out.data()), text.c_str()) == nullptr) return std::nullopt;
  return out;
}

Status WriteFileWithMode(const std::string& path, const std::string& contents, mode_t mode, bool overwrite) {
  int flags = O_WRONLY | O_CREAT | O_TRUNC | O_CLOEXEC;
  if (!overwrite) flags |= O_EXCL;
  const int fd = ::open(path.c_str(), flags, mode);
  if (fd < 0) {
    const int err = errno;
    if (err == EEXIST) return Status::AlreadyExists(path + " exists (pass --force to overwrite)");
    return Status::Unavailable("cannot create " + path + ": " + std::strerror(err));
  }
  // The mode of an existing file is not changed by open(): set it explicitly.
  Status status;
  if (::fchmod(fd, mode) != 0) status = Status::Unavailable("cannot chmod " + path + ": " + std::strerror(errno));
  std::size_t done = 0;
  while (status.ok() && done < contents.size()) {
    const ssize_t n = ::write(fd, contents.data() + done, contents.size() - done);
    if (n < 0) {
      if (errno == EINTR) continue;
      status = Status::Unavailable("cannot write " + path + ": " + std::strerror(errno));
      break;
    }
    done += static_cast<std::size_t>(n);
  }
  if (status.ok() && ::fsync(fd) != 0) status = Status::Unavailable("cannot sync " + path + ": " + std::strerror(errno));
  ::close(fd);
  return status;
}

Result<std::string> ReadWholeFile(const std::string& path) {
  std::ifstream in(path, std::ios::binary);
  if (!in) return Status::NotFound("cannot read " + path);
  std::ostringstream ss;
  ss << in.rdbuf();
  return ss.str();
}

}  // namespace

const char* RoleName(Role role) { return role == Role::kAdmin ? "admin" : "reader"; }

std::optional<Role> ParseRole(std::string_view name) {
  if (name == "admin") return Role::kAdmin;
  if (name == "reader") return Role::kReader;
  return std::nullopt;
}

bool IsZ85Key(std::string_view key) { return DecodeZ85Key(key).has_value(); }

Result<std::vector<AuthorizedKey>> ParseAuthorizedKeys(std::string_view text) {
  std::vector<AuthorizedKey> keys;
  std::set<std::string> seen;
  std::size_t line_no = 0;
  while (!text.empty()) {
    const auto nl = text.find('\n');
    std::string_view line = text.substr(0, nl);
    text = nl == std::string_view::npos ? std::string_view{} : text.substr(nl + 1);
    ++line_no;
    // '#' starts a comment at the start of a word only: it is also a Z85 digit (never the
    // first of a key, since 85^4 * 84 > 2^32, but possible inside one).
    for (std::size_t i = 0; i < line.size(); ++i) {
      if (line[i] == '#' && (i == 0 || line[i - 1] == ' ' || line[i - 1] == '\t')) {
        line = line.substr(0, i);
        break;
      }
    }
    std::istringstream fields{std::string(Trim(line))};
    std::string role_name, key, name, extra;
    if (!(fields >> role_name)) continue;  // blank or comment
    const std::string where = "authorized keys line " + std::to_string(line_no);
    fields >> key >> name >> extra;
    if (!extra.empty()) return Status::InvalidArgument(where + ": expected `<role> <public-key> [name]`");
    const std::optional<Role> role = ParseRole(role_name);
    if (!role) return Status::InvalidArgument(where + ": unknown role '" + role_name + "' (reader or admin)");
    if (!IsZ85Key(key)) {
      return Status::InvalidArgument(where + ": '" + key + "' is not a Curve public key (40 characters of Z85)");
    }
    if (!seen.insert(key).second) return Status::InvalidArgument(where + ": key listed twice");
    AuthorizedKey entry;
    entry.public_key = key;
    entry.role = *role;
    entry.name = name.empty() ? key.substr(0, 8) : name;
    keys.push_back(std::move(entry));
  }
  return keys;
}

Result<std::vector<AuthorizedKey>> LoadAuthorizedKeys(const std::string& path) {
  TF_ASSIGN_OR_RETURN(const std::string text, ReadWholeFile(path));
  auto keys = ParseAuthorizedKeys(text);
  if (!keys.ok()) return keys.status().WithContext(path);
  return keys;
}

Result<std::string> ReadZ85KeyFile(const std::string& path, std::string_view field) {
  TF_ASSIGN_OR_RETURN(const std::string text, ReadWholeFile(path));
  const std::string_view bare = Trim(text);
  if (bare.size() == 40) {
    if (!IsZ85Key(bare)) return Status::InvalidArgument(path + ": not a valid Z85 key");
    return std::string(bare);
  }
  // zcert: a line `    secret-key = "<40 chars>"`.
  std::istringstream lines(text);
  std::string line;
  while (std::getline(lines, line)) {
    const std::string_view l = Trim(line);
    if (l.substr(0, field.size()) != field) continue;
    const auto open = l.find('"');
    const auto close = l.rfind('"');
    if (open == std::string_view::npos || close <= open) continue;
    const std::string_view key = l.substr(open + 1, close - open - 1);
    if (!IsZ85Key(key)) return Status::InvalidArgument(path + ": " + std::string(field) + " is not a valid Z85 key");
    return std::string(key);
  }
  return Status::NotFound(path + ": no 40-character Z85 key and no `" + std::string(field) + " = \"...\"` line");
}

Status WriteKeyPair(const std::string& prefix, bool overwrite) {
  if (!zmq_has("curve")) return Status::Unavailable("this libzmq was built without CurveZMQ");
  char public_key[41] = {};
  char secret_key[41] = {};
  if (zmq_curve_keypair(public_key, secret_key) != 0) {
    return Status::Internal(std::string("zmq_curve_keypair: ") + zmq_strerror(zmq_errno()));
  }
  const std::string key_path = prefix + ".key";
  const std::string pub_path = prefix + ".pub";
  if (!overwrite) {
    struct stat st {};
    for (const std::string& p : {key_path, pub_path}) {
      if (::stat(p.c_str(), &st) == 0) return Status::AlreadyExists(p + " exists (pass --force to overwrite)");
    }
  }
  TF_RETURN_IF_ERROR(WriteFileWithMode(key_path, std::string(secret_key) + "\n", 0600, overwrite));
  return WriteFileWithMode(pub_path, std::string(public_key) + "\n", 0644, overwrite);
}

std::string UserIdFor(const AuthorizedKey& key) { return std::string(RoleName(key.role)) + ":" + key.name; }

std::optional<Role> RoleFromUserId(std::string_view user_id) {
  const auto colon = user_id.find(':');
  if (colon == std::string_view::npos) return std::nullopt;
  return ParseRole(user_id.substr(0, colon));
}

// ---- ZapHandler -----------------------------------------------------------------------

Result<std::unique_ptr<ZapHandler>> ZapHandler::Start(zmq::context_t& context,
                                                      const std::vector<AuthorizedKey>& keys) {
  std::unique_ptr<ZapHandler> handler(new ZapHandler());
  for (const AuthorizedKey& k : keys) {
    std::optional<std::string> binary = DecodeZ85Key(k.public_key);
    if (!binary) return Status::InvalidArgument("not a Z85 key: " + k.public_key);
    handler->keys_.emplace(std::move(*binary), k);
  }
  try {
    handler->socket_ = std::make_unique<zmq::socket_t>(context, zmq::socket_type::rep);
    handler->socket_->set(zmq::sockopt::linger, 0);
    handler->socket_->bind(kZapEndpoint);
  } catch (const zmq::error_t& e) {
    return Status::Unavailable(std::string("cannot bind the ZAP handler on ") + kZapEndpoint + ": " + e.what());
  }
  handler->thread_ = std::thread([h = handler.get()] { h->Run(); });
  return handler;
}

ZapHandler::~ZapHandler() { Stop(); }

void ZapHandler::Stop() {
  stop_.store(true);
  if (thread_.joinable()) thread_.join();
  socket_.reset();
}

void ZapHandler::Run() {
  while (!stop_.load()) {
    try {
      zmq::pollitem_t item{socket_->handle(), 0, ZMQ_POLLIN, 0};
      if (zmq::poll(&item, 1, std::chrono::milliseconds(100)) == 0) continue;
      std::vector<zmq::message_t> frames;
      while (true) {
        zmq::message_t frame;
        if (!socket_->recv(frame, zmq::recv_flags::dontwait)) break;
        const bool more = frame.more();
        frames.push_back(std::move(frame));
        if (!more) break;
      }
      if (frames.empty()) continue;
      // RFC 27: version, request id, domain, address, identity, mechanism, credentials...
      std::string status_code = "400";
      std::string status_text = "unknown client key";
      std::string user_id;
      const std::string request_id = frames.size() > 1 ? frames[1].to_string() : std::string();
      const std::string address = frames.size() > 3 ? frames[3].to_string() : std::string();
      if (frames.size() < 6 || frames[0].to_string_view() != "1.0") {
        status_code = "500";
        status_text = "malformed ZAP request";
      } else if (frames[5].to_string_view() != "CURVE" || frames.size() < 7) {
        status_text = "only CURVE clients are accepted";
      } else if (auto it = keys_.find(frames[6].to_string()); it != keys_.end()) {
        status_code = "200";
        status_text = "OK";
        user_id = UserIdFor(it->second);
      }
      if (status_code == "200") {
        spdlog::debug("zap accept peer={} user={}", address, user_id);
      } else {
        spdlog::info("zap refuse peer={} mechanism={} reason=\"{}\"", address,
                     frames.size() > 5 ? frames[5].to_string() : std::string("?"), status_text);
      }
      socket_->send(zmq::buffer(std::string_view("1.0")), zmq::send_flags::sndmore);
      socket_->send(zmq::buffer(request_id), zmq::send_flags::sndmore);
      socket_->send(zmq::buffer(status_code), zmq::send_flags::sndmore);
      socket_->send(zmq::buffer(status_text), zmq::send_flags::sndmore);
      socket_->send(zmq::buffer(user_id), zmq::send_flags::sndmore);
      socket_->send(zmq::message_t(), zmq::send_flags::none);  // no metadata
    } catch (const zmq::error_t& e) {
      if (e.num() == ETERM) return;
      spdlog::error("zap handler: {}", e.what());
    }
  }
}

}  // namespace traceflow::server
