// Authentication and roles of tracebank-server (SPEC §9, docs/protocol.md "Security").
//
// With CurveZMQ, every client key must be listed in an authorized-keys file with a role;
// the ZapHandler answers libzmq's ZAP requests (RFC 27, inproc://zeromq.zap.01), refuses
// unknown keys, and sets the connection's User-Id to "<role>:<name>", which the server reads
// from every message (zmq_msg_gets "User-Id") and enforces per method. Without Curve every
// client is an admin.
// Thread safety: the free functions are pure or do their own file I/O and may be called
// from anywhere; a ZapHandler runs its own thread and is started and stopped by one owner.
#pragma once

#include <atomic>
#include <map>
#include <optional>
#include <string>
#include <string_view>
#include <thread>
#include <vector>

#include <zmq.hpp>

#include "common/status.h"

namespace traceflow::server {

// What a caller may do: readers retrieve and record, admins may also import and manage.
enum class Role { kReader, kAdmin };

// "reader" or "admin".
const char* RoleName(Role role);
// The role named `name` ("reader" / "admin"), or nullopt.
std::optional<Role> ParseRole(std::string_view name);

// One line of the authorized-keys file.
struct AuthorizedKey {
  std::string public_key;  // the client's Curve public key, 40 characters of Z85
  Role role = Role::kReader;
  std::string name;        // for logs; defaults to the key's first 8 characters
};

// Parses an authorized-keys file: one key per line, `<role> <z85-public-key> [name]`; a
// word starting with '#' starts a comment (a '#' inside a key is a Z85 digit); blank lines
// are skipped. INVALID_ARGUMENT naming the line on a bad
// role, a key that is not 40 characters of valid Z85, or a key listed twice.
Result<std::vector<AuthorizedKey>> ParseAuthorizedKeys(std::string_view text);
// Reads and parses the file at `path`; NOT_FOUND if it cannot be read.
Result<std::vector<AuthorizedKey>> LoadAuthorizedKeys(const std::string& path);

// Reads one Z85 key from `path`: the bare 40-character key (surrounding whitespace ignored)
// or a zcert file with a line `<field> = "..."` (field "public-key" or "secret-key").
// INVALID_ARGUMENT if it is not valid Z85 of 32 bytes; NOT_FOUND if unreadable or absent.
Result<std::string> ReadZ85KeyFile(const std::string& path, std::string_view field);

// True when `key` is 40 characters of Z85 that decode to 32 bytes.
bool IsZ85Key(std::string_view key);

// Writes a new Curve key pair: `prefix`.key (the secret key, mode 0600) and `prefix`.pub
// (the public key, mode 0644), each one line of Z85. ALREADY_EXISTS if either file exists
// and `overwrite` is false; UNAVAILABLE if libzmq was built without Curve.
Status WriteKeyPair(const std::string& prefix, bool overwrite);

// The User-Id the ZAP handler gives a key: "<role>:<name>".
std::string UserIdFor(const AuthorizedKey& key);
// The role encoded in a User-Id by UserIdFor, or nullopt for anything else.
std::optional<Role> RoleFromUserId(std::string_view user_id);

// The ZAP handler: a thread answering libzmq's authentication requests for `context`.
class ZapHandler {
 public:
  // Binds inproc://zeromq.zap.01 in `context` (before any Curve socket binds, so that no
  // handshake can go unanswered) and starts the thread. UNAVAILABLE if the bind fails.
  static Result<std::unique_ptr<ZapHandler>> Start(zmq::context_t& context,
                                                   const std::vector<AuthorizedKey>& keys);
  ~ZapHandler();  // Stop()
  ZapHandler(const ZapHandler&) = delete;
  ZapHandler& operator=(const ZapHandler&) = delete;

  // Stops the thread and closes its socket; idempotent.
  void Stop();

 private:
  ZapHandler() = default;
  void Run();

  std::map<std::string, AuthorizedKey> keys_;  // binary public key (32 bytes) -> entry
  std::unique_ptr<zmq::socket_t> socket_;
  std::atomic<bool> stop_{false};
  std::thread thread_;
};

}  // namespace traceflow::server
