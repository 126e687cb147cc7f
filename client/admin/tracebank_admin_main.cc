// tracebank-admin: the operator's command line for a TraceBank (docs/stacking.md,
// docs/trace-files.md). It talks to a running tracebank-server (--server, the default) or
// opens a database file directly (--db) when no server runs on it.
//
//   tracebank-admin create --bank B --action-dim 7 [--key-dim 128] [--stride 5] [--head F]
//   tracebank-admin import --bank B FILE... [--task T] [--keys DS] ...
//   tracebank-admin episodes --bank B [--state labeled] ;  label --episode ID --success
//   tracebank-admin stack --bank B --rule joint [--dry-run] ;  rounds / pin / unpin / fork
//   tracebank-admin stats / export / backup / verify
//
// Exit status: 0 on success, 1 when a call failed (the message says why), 2 on bad usage.
#include <algorithm>
#include <chrono>
#include <ctime>
#include <filesystem>
#include <cstdio>
#include <cstdlib>
#include <iostream>
#include <map>
#include <memory>
#include <optional>
#include <string>
#include <vector>

#include <CLI/CLI.hpp>
#include <google/protobuf/util/json_util.h>
#include <nlohmann/json.hpp>
#include <spdlog/spdlog.h>

#include "bank/postgres_db.h"
#include "bank/trace_store.h"
#include "client/admin/admin_backend.h"
#include "client/admin/trace_files.h"
#include "common/console/progress_line.h"
#include "proto/tensor_codec.h"
#include "traceflow/v1/tracebank.pb.h"

namespace {

namespace v1 = traceflow::v1;
namespace admin = traceflow::admin;
namespace bank = traceflow::bank;
using traceflow::Result;
using traceflow::Status;
using json = nlohmann::json;

struct Globals {
  std::string server = "tcp://127.0.0.1:5555";
  std::string db;
  bool create_db = false;
  int deadline_ms = 60000;
  std::string curve_server_key;
  std::string curve_client_secret;
  bool json_output = false;
  std::string progress = "auto";  // --progress-mode: auto, tty, plain or off
  traceflow::console::ProgressMode progress_mode = traceflow::console::ProgressMode::kOff;  // parsed
};

Result<std::unique_ptr<admin::AdminBackend>> Connect(const Globals& g, bool create) {
  if (!g.db.empty()) return admin::OpenDatabase(g.db, create || g.create_db);
  traceflow::client::ClientOptions o;
  o.endpoint = g.server;
  o.deadline = std::chrono::milliseconds(g.deadline_ms);
  if (!g.curve_server_key.empty() || !g.curve_client_secret.empty()) {
    if (g.curve_server_key.empty() || g.curve_client_secret.empty()) {
      return Status::InvalidArgument("Curve needs both --curve-server-key and --curve-secret-key");
    }
    TF_ASSIGN_OR_RETURN(o.curve, traceflow::client::LoadCurveClientKeys(g.curve_server_key, g.curve_client_secret));
  }
  return admin::ConnectServer(std::move(o));
}

int Fail(const Status& s) {
  std::fprintf(stderr, "tracebank-admin: %s\n", s.ToString().c_str());
  return 1;
}

// Progress of import, export and verify on stderr (common/console/progress_line.h): silent
// for work done within a second, so that small files and scripts see no extra lines.
traceflow::console::ProgressOptions AdminProgress(const Globals& g, const char* unit = "traces") {
  traceflow::console::ProgressOptions o;
  o.mode = g.progress_mode;
  o.delay = std::chrono::seconds(1);
  o.unit = unit;
  o.rate_unit = std::string(unit) + "/s";
  return o;
}

void EncodeTrace(const bank::TraceData& t, int key_dim, int action_dim, int head_dim, v1::Trace* out) {
  out->set_task(t.task);
  out->set_success(t.outcome == bank::Outcome::kSuccess);
  out->set_rollout(t.source == bank::Source::kRollout);
  out->set_metadata_json(t.metadata_json);
  const std::int64_t L = t.length;
  traceflow::proto::EncodeTensor(t.actions, {L, action_dim}, out->mutable_actions());
  if (!t.keys.empty()) traceflow::proto::EncodeTensor(t.keys, {L, key_dim}, out->mutable_keys());
  if (!t.progress.empty()) traceflow::proto::EncodeTensor(t.progress, {L}, out->mutable_progress());
  if (!t.gripper.empty()) traceflow::proto::EncodeTensor(t.gripper, {L}, out->mutable_gripper());
  if (!t.head_inputs.empty()) traceflow::proto::EncodeTensor(t.head_inputs, {L, head_dim}, out->mutable_head_inputs());
}

Result<bank::StoredTrace> DecodeStored(const v1::StoredTrace& s) {
  bank::StoredTrace out;
  out.trace_id = s.trace_id();
  out.round = s.round();
  const v1::Trace& t = s.trace();
  bank::TraceData& d = out.data;
  d.task = t.task();
  d.outcome = t.success() ? bank::Outcome::kSuccess : bank::Outcome::kFailure;
  d.source = t.rollout() ? bank::Source::kRollout : bank::Source::kTrain;
  d.metadata_json = t.metadata_json();
  TF_ASSIGN_OR_RETURN(auto actions, traceflow::proto::DecodeTensor(t.actions(), "actions"));
  d.length = actions.shape.empty() ? 0 : actions.shape[0];
  d.actions = std::move(actions.values);
  TF_ASSIGN_OR_RETURN(auto keys, traceflow::proto::DecodeTensor(t.keys(), "keys"));
  d.keys = std::move(keys.values);
  TF_ASSIGN_OR_RETURN(auto progress, traceflow::proto::DecodeTensor(t.progress(), "progress"));
  d.progress = std::move(progress.values);
  if (t.has_gripper()) {
    TF_ASSIGN_OR_RETURN(auto g, traceflow::proto::DecodeTensor(t.gripper(), "gripper"));
    d.gripper = std::move(g.values);
  }
  if (t.has_head_inputs()) {
    TF_ASSIGN_OR_RETURN(auto h, traceflow::proto::DecodeTensor(t.head_inputs(), "head_inputs"));
    d.head_inputs = std::move(h.values);
  }
  return out;
}

const char* StateName(v1::EpisodeState s) {
  switch (s) {
    case v1::EPISODE_STATE_RECORDING: return "recording";
    case v1::EPISODE_STATE_LABELED: return "labeled";
    case v1::EPISODE_STATE_ADMITTED: return "admitted";
    case v1::EPISODE_STATE_REJECTED: return "rejected";
    default: return "unknown";
  }
}

Result<v1::EpisodeState> ParseState(const std::string& s) {
  if (s == "pending" || s == "recording") return v1::EPISODE_STATE_RECORDING;
  if (s == "labeled") return v1::EPISODE_STATE_LABELED;
  if (s == "admitted") return v1::EPISODE_STATE_ADMITTED;
  if (s == "rejected") return v1::EPISODE_STATE_REJECTED;
  return Status::InvalidArgument("unknown episode state '" + s + "' (pending, labeled, admitted, rejected)");
}

Result<v1::AdmissionRule> ParseRule(const std::string& s) {
  if (s == "success") return v1::ADMISSION_RULE_SUCCESS;
  if (s == "failure") return v1::ADMISSION_RULE_FAILURE;
  if (s == "joint") return v1::ADMISSION_RULE_JOINT;
  return Status::InvalidArgument("unknown admission rule '" + s + "' (success, failure, joint)");
}

Result<bank::Outcome> ParseOutcome(const std::string& s) {
  if (s == "success") return bank::Outcome::kSuccess;
  if (s == "failure") return bank::Outcome::kFailure;
  return Status::InvalidArgument("outcome must be success or failure, got '" + s + "'");
}

Result<v1::BankInfo> GetBank(admin::AdminBackend& b, const std::string& name) {
  v1::GetInfoRequest req;
  req.set_bank(name);
  TF_ASSIGN_OR_RETURN(v1::GetInfoReply rep, admin::Invoke<v1::GetInfoReply>(b, "GetInfo", req, true));
  if (rep.banks_size() != 1) return Status::NotFound("no bank named '" + name + "'");
  return rep.banks(0);
}

void PrintBank(const v1::BankInfo& b) {
  std::printf("bank %s: key_dim %u, action_dim %u, stride %u, head %s%s\n", b.name().c_str(), b.key_dim(),
              b.action_dim(), b.anchor_stride(), b.head_fingerprint().empty() ? "(none)" : b.head_fingerprint().substr(0, 16).c_str(),
              b.head_fingerprint().empty() ? "" : (b.head_loaded() ? " (loaded)" : " (NOT loaded: tokens only)"));
  std::printf("  latest round %lld%s%s\n", static_cast<long long>(b.latest_round()),
              b.has_pinned_round() ? (", pinned to round " + std::to_string(b.pinned_round())).c_str() : "",
              b.parent().empty() ? "" : (", fork of '" + b.parent() + "' at round " + std::to_string(b.fork_round())).c_str());
  std::printf("  traces: %lld success, %lld failure; anchors: %lld success, %lld failure; truncated episodes: %lld\n",
              static_cast<long long>(b.traces().success()), static_cast<long long>(b.traces().failure()),
              static_cast<long long>(b.anchors().success()), static_cast<long long>(b.anchors().failure()),
              static_cast<long long>(b.truncated_episodes()));
}

}  // namespace

int main(int argc, char** argv) {
  CLI::App app{"tracebank-admin: create TraceBanks, import traces, label episodes, stack, pin and fork rounds"};
  app.require_subcommand(1);
  app.fallthrough();  // global options may follow the subcommand
  Globals g;
  app.add_option("--server", g.server, "tracebank-server endpoint")->capture_default_str()->envname("TRACEFLOW_SERVER");
  app.add_option("--db", g.db, "Open this database file directly instead (no server may run on it)");
  app.add_option("--deadline-ms", g.deadline_ms, "Deadline of each call to the server")->capture_default_str();
  app.add_option("--curve-server-key", g.curve_server_key, "File with the server's Curve public key");
  app.add_option("--curve-secret-key", g.curve_client_secret, "File with this client's Curve secret key (admin role)");
  app.add_flag("--json", g.json_output, "Print replies as JSON (for scripts)");
  app.add_option("--progress-mode", g.progress,
                 "Progress of import, export and verify on stderr once they take over a second: auto (tty when "
                 "stderr is a terminal, else plain), tty (one line updated in place), plain (a line every 10 s and "
                 "a final one) or off. (import's own --progress names a dataset.)")
      ->check(CLI::IsMember({"auto", "tty", "plain", "off"}))
      ->capture_default_str()
      ->envname("TRACEFLOW_PROGRESS");

  // ---- create ----
  auto* create = app.add_subcommand("create", "Create a bank");
  std::string c_bank, c_head;
  unsigned c_key_dim = 0, c_action_dim = 0, c_stride = 5;
  create->add_option("--bank", c_bank, "Bank name ([A-Za-z0-9_.-], up to 128)")->required();
  create->add_option("--action-dim", c_action_dim, "d_robot: floats per executed action")->required();
  create->add_option("--key-dim", c_key_dim, "Key dimension (0: from the head)")->capture_default_str();
  create->add_option("--stride", c_stride, "Anchor stride D")->capture_default_str();
  create->add_option("--head", c_head, "Retrieval-head safetensors file (a path the server can read)");

  // ---- import ----
  auto* import = app.add_subcommand("import", "Import training traces (round 0) from HDF5 / .npz / .npy files");
  std::string i_bank, i_outcome = "success";
  std::vector<std::string> i_files;
  admin::TraceFileOptions i_opts;
  std::size_t i_batch = 16;
  bool i_dry = false;
  import->add_option("--bank", i_bank, "Bank to import into")->required();
  import->add_option("files", i_files, "HDF5 files, .npz files or directories of .npy files")->required()->check(CLI::ExistingPath);
  import->add_option("--task", i_opts.hdf5.task, "Task name for traces whose file names none");
  import->add_option("--group", i_opts.hdf5.group, "HDF5 group with one subgroup per demo")->capture_default_str();
  import->add_option("--keys", i_opts.hdf5.keys, "HDF5 dataset of retrieval keys, per demo (\"\" = none)")->capture_default_str();
  import->add_option("--head-inputs", i_opts.hdf5.head_inputs, "HDF5 dataset of raw head inputs, per demo");
  import->add_option("--actions", i_opts.hdf5.actions, "HDF5 dataset of executed actions")->capture_default_str();
  import->add_option("--gripper", i_opts.hdf5.gripper, "HDF5 dataset of gripper values (L or L x c)");
  import->add_option("--gripper-column", i_opts.hdf5.gripper_column, "Column of an L x c gripper dataset");
  import->add_option("--progress", i_opts.hdf5.progress, "HDF5 dataset of progress values (default step/(L-1))");
  import->add_option("--outcome", i_outcome, "Terminal bit of traces that carry none: success or failure")->capture_default_str();
  import->add_option("--max-demos", i_opts.hdf5.max_demos, "At most this many demos per file (0 = all)");
  import->add_option("--batch", i_batch, "Traces per ImportTraces call")->capture_default_str()->check(CLI::Range(1, 10000));
  import->add_flag("--dry-run", i_dry, "Read and check the files, print the summary, import nothing");

  // ---- episodes / label ----
  auto* episodes = app.add_subcommand("episodes", "List recorded episodes (pending, labeled, admitted, rejected)");
  std::string e_bank;
  std::vector<std::string> e_states;
  std::optional<long long> e_round;
  episodes->add_option("--bank", e_bank, "Bank")->required();
  episodes->add_option("--state", e_states, "Only these states: pending, labeled, admitted, rejected");
  episodes->add_option("--round", e_round, "Only episodes collected under this round");

  auto* label = app.add_subcommand("label", "Set the terminal bit of an episode");
  long long l_episode = 0;
  bool l_success = false, l_failure = false, l_relabel = false;
  std::string l_meta;
  label->add_option("--episode", l_episode, "Episode id")->required();
  auto* l_s = label->add_flag("--success", l_success, "The episode succeeded");
  auto* l_f = label->add_flag("--failure", l_failure, "The episode failed");
  l_s->excludes(l_f);
  label->add_flag("--relabel", l_relabel, "Allow changing the bit of a labeled, not yet stacked episode");
  label->add_option("--metadata", l_meta, "Replace the episode's metadata with this JSON object");

  // ---- stack ----
  auto* stack = app.add_subcommand("stack", "Stack round r+1 from the labeled episodes of round r");
  std::string s_bank, s_rule;
  bool s_dry = false, s_landmarks = false;
  std::optional<long long> s_expected;
  std::optional<unsigned> s_m;
  std::optional<float> s_alpha, s_delta, s_fmax;
  stack->add_option("--bank", s_bank, "Bank")->required();
  stack->add_option("--rule", s_rule, "Admission rule: success, failure or joint")->required();
  stack->add_flag("--dry-run", s_dry, "Print what would be admitted and the normalized lengths; write nothing");
  stack->add_option("--expected-round", s_expected, "Refuse unless the bank's latest round is this one");
  stack->add_option("--vote-neighbors", s_m, "M: round-0 anchors voting per step (default 16)");
  stack->add_option("--runtime-blend", s_alpha, "alpha: blend of the runtime clock (default 0)");
  stack->add_option("--runtime-clip", s_delta, "delta: clip of the runtime clock around the vote (default 0.1)");
  stack->add_option("--max-forward", s_fmax, "F_max: increment limit factor (default 3)");
  stack->add_flag("--gripper-landmarks", s_landmarks, "Warp successes so gripper events meet round 0's landmarks");

  // ---- rounds / pin / unpin / fork / stats ----
  auto* rounds = app.add_subcommand("rounds", "List a bank's rounds with their trace counts");
  std::string r_bank;
  rounds->add_option("--bank", r_bank, "Bank")->required();
  auto* pin = app.add_subcommand("pin", "Pin a bank to a round: new sessions see that round");
  std::string p_bank;
  long long p_round = 0;
  pin->add_option("--bank", p_bank, "Bank")->required();
  pin->add_option("--round", p_round, "Committed round")->required();
  auto* unpin = app.add_subcommand("unpin", "Unpin a bank: new sessions see its latest round");
  std::string u_bank;
  unpin->add_option("--bank", u_bank, "Bank")->required();
  auto* fork = app.add_subcommand("fork", "Fork a bank at a round into a new bank sharing its traces");
  std::string f_bank, f_name;
  std::optional<long long> f_round;
  fork->add_option("--bank", f_bank, "Bank to fork")->required();
  fork->add_option("--round", f_round, "Round to fork at (default: the latest)");
  fork->add_option("--name", f_name, "Name of the new bank")->required();
  auto* stats = app.add_subcommand("stats", "Banks with their rounds and counts, and the server's request stats");
  std::string st_bank;
  stats->add_option("--bank", st_bank, "Only this bank");

  // ---- export / backup / verify ----
  auto* exp = app.add_subcommand("export", "Write traces back to an HDF5 file (the import layout)");
  std::string x_bank, x_out;
  std::vector<long long> x_traces;
  std::optional<long long> x_round;
  bool x_overwrite = false;
  exp->add_option("--bank", x_bank, "Bank")->required();
  exp->add_option("--trace", x_traces, "Trace ids to export");
  exp->add_option("--round", x_round, "Export every trace admitted in this round");
  exp->add_option("--out", x_out, "HDF5 file to write")->required();
  exp->add_flag("--overwrite", x_overwrite, "Replace an existing file");
  auto* backup = app.add_subcommand("backup", "Online backup of the database (on the server's filesystem with --server)");
  std::string b_out;
  backup->add_option("--out", b_out, "Backup file (must not exist)")->required();
  auto* verify = app.add_subcommand("verify", "Integrity check and every invariant of every bank");
  // Store to store, without a server: SQLite file ↔ PostgreSQL URL (docs/operations.md).
  auto* copy = app.add_subcommand(
      "copy", "Copy a whole store (file or postgresql:// URL) into an empty one, then check the two are equal");
  std::string cp_from, cp_to;
  copy->add_option("--from", cp_from, "Source store: an SQLite file or a postgresql:// URL")->required();
  copy->add_option("--to", cp_to, "Target store (created if missing; must hold no bank, head, task or episode)")
      ->required();
  auto* compare = app.add_subcommand("compare", "Say whether two stores hold the same rows (content digests)");
  std::string cmp_a, cmp_b;
  compare->add_option("first", cmp_a, "A store: an SQLite file or a postgresql:// URL")->required();
  compare->add_option("second", cmp_b, "Another store")->required();

  CLI11_PARSE(app, argc, argv);
  spdlog::set_level(spdlog::level::warn);  // the engine's load lines are not the operator's output
  {
    auto mode = traceflow::console::ParseProgressMode(g.progress);
    if (!mode.ok()) return Fail(mode.status().WithContext("--progress-mode"));
    g.progress_mode = *mode;
  }

  if (copy->parsed() || compare->parsed()) {
    // No server here: a store must not be copied while a server writes to it (its copy
    // would be a consistent snapshot, but the later writes would be missed).
    bank::TraceStoreOptions existing;
    existing.create_if_missing = false;
    auto open = [&](const std::string& where, const bank::TraceStoreOptions& o) {
      auto s = bank::TraceStore::Open(where, o);
      if (!s.ok()) return Result<std::unique_ptr<bank::TraceStore>>(s.status().WithContext("opening " + where));
      return s;
    };
    if (copy->parsed()) {
      auto from = open(cp_from, existing);
      if (!from.ok()) return Fail(from.status());
      // A target file this command creates is removed again when the copy fails, so that a
      // failed copy leaves nothing that reads as an (empty) store.
      const bool new_file = !bank::postgres::IsUrl(cp_to) && !std::filesystem::exists(cp_to);
      auto remove_new_file = [&] {
        if (!new_file) return;
        std::error_code ec;
        for (const char* suffix : {"", "-wal", "-shm"}) std::filesystem::remove(cp_to + suffix, ec);
      };
      auto to = open(cp_to, bank::TraceStoreOptions{});
      if (!to.ok()) {
        remove_new_file();
        return Fail(to.status());
      }
      const auto start = std::chrono::steady_clock::now();
      Result<std::int64_t> rows = Status::Internal("not called");
      {
        traceflow::console::ProgressLine copying("copy " + (*from)->Location() + " -> " + (*to)->Location(), 0,
                                                 AdminProgress(g));
        traceflow::console::ProgressTicker ticker(copying);  // one transaction: only the elapsed time is known
        rows = (*from)->CopyTo(**to);
      }
      if (!rows.ok()) {
        to->reset();  // closed before its file is removed
        remove_new_file();
        return Fail(rows.status());
      }
      auto d1 = (*from)->ContentDigest();
      auto d2 = (*to)->ContentDigest();
      if (!d1.ok()) return Fail(d1.status());
      if (!d2.ok()) return Fail(d2.status());
      const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
      std::printf("copied %lld rows from %s to %s in %.1f s; content digest %s: %s\n", static_cast<long long>(*rows),
                  (*from)->Location().c_str(), (*to)->Location().c_str(), secs, d1->substr(0, 16).c_str(),
                  *d1 == *d2 ? "equal" : "DIFFERENT");
      return *d1 == *d2 ? 0 : 1;
    }
    auto a = open(cmp_a, existing);
    if (!a.ok()) return Fail(a.status());
    auto b2 = open(cmp_b, existing);
    if (!b2.ok()) return Fail(b2.status());
    auto d1 = (*a)->ContentDigest();
    if (!d1.ok()) return Fail(d1.status());
    auto d2 = (*b2)->ContentDigest();
    if (!d2.ok()) return Fail(d2.status());
    std::printf("%s %s\n%s %s\n%s\n", d1->c_str(), (*a)->Location().c_str(), d2->c_str(), (*b2)->Location().c_str(),
                *d1 == *d2 ? "equal" : "DIFFERENT");
    return *d1 == *d2 ? 0 : 1;
  }

  auto connected = Connect(g, create->parsed());
  if (!connected.ok()) return Fail(connected.status());
  admin::AdminBackend& b = **connected;
  auto print_json = [&](const google::protobuf::Message& m) {
    std::string out;
    (void)google::protobuf::util::MessageToJsonString(m, &out);
    std::printf("%s\n", out.c_str());
  };

  if (create->parsed()) {
    v1::CreateBankRequest req;
    req.set_name(c_bank);
    req.set_key_dim(c_key_dim);
    req.set_action_dim(c_action_dim);
    req.set_anchor_stride(c_stride);
    req.set_head_path(c_head);
    auto rep = admin::Invoke<v1::CreateBankReply>(b, "CreateBank", req, false);
    if (!rep.ok()) return Fail(rep.status());
    g.json_output ? print_json(*rep) : PrintBank(rep->bank());
    return 0;
  }

  if (import->parsed()) {
    auto outcome = ParseOutcome(i_outcome);
    if (!outcome.ok()) return Fail(outcome.status());
    i_opts.hdf5.outcome = i_opts.numpy.outcome = *outcome;
    i_opts.numpy.task = i_opts.hdf5.task;
    auto info = GetBank(b, i_bank);
    if (!info.ok()) return Fail(info.status());
    const auto start = std::chrono::steady_clock::now();
    std::vector<bank::TraceData> traces;
    for (const std::string& file : i_files) {
      traceflow::console::ProgressLine reading("reading " + file, 0, AdminProgress(g));
      auto read = admin::ReadTraceFile(file, i_opts, [&](std::size_t d, std::size_t t) {
        reading.SetTotal(t);
        reading.Set(d);
      });
      reading.Finish();
      if (!read.ok()) return Fail(read.status());
      for (auto& t : *read) traces.push_back(std::move(t));
    }
    std::map<std::string, std::size_t> per_task;
    std::int64_t steps = 0;
    for (const auto& t : traces) {
      ++per_task[t.task];
      steps += t.length;
    }
    std::vector<std::int64_t> ids;
    if (!i_dry) {
      traceflow::console::ProgressOptions shown = AdminProgress(g);
      shown.second_unit = "steps";
      traceflow::console::ProgressLine sending("importing into " + i_bank, traces.size(), shown);
      for (std::size_t at = 0; at < traces.size(); at += i_batch) {
        v1::ImportTracesRequest req;
        req.set_bank(i_bank);
        const std::size_t end = std::min(traces.size(), at + i_batch);
        for (std::size_t i = at; i < end; ++i) {
          EncodeTrace(traces[i], static_cast<int>(info->key_dim()), static_cast<int>(info->action_dim()),
                      static_cast<int>(info->head_input_dim()), req.add_traces());
        }
        auto rep = admin::Invoke<v1::ImportTracesReply>(b, "ImportTraces", req, false);
        if (!rep.ok()) {
          sending.Finish();
          return Fail(rep.status().WithContext(std::to_string(ids.size()) + " of " + std::to_string(traces.size()) +
                                               " traces were imported before this batch (traces " + std::to_string(at) +
                                               ".." + std::to_string(end - 1) + ")"));
        }
        ids.insert(ids.end(), rep->trace_ids().begin(), rep->trace_ids().end());
        std::size_t batch_steps = 0;
        for (std::size_t i = at; i < end; ++i) batch_steps += static_cast<std::size_t>(traces[i].length);
        sending.Add(end - at, batch_steps);
      }
      sending.Finish();
    }
    const double secs = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
    std::printf("%s %zu traces (%lld steps) from %zu file(s) into '%s' in %.1f s\n", i_dry ? "checked" : "imported",
                traces.size(), static_cast<long long>(steps), i_files.size(), i_bank.c_str(), secs);
    for (const auto& [task, n] : per_task) std::printf("  %-40s %zu traces\n", task.c_str(), n);
    if (!ids.empty()) {
      std::printf("  trace ids %lld..%lld\n", static_cast<long long>(ids.front()), static_cast<long long>(ids.back()));
    }
    return 0;
  }

  if (episodes->parsed()) {
    v1::ListEpisodesRequest req;
    req.set_bank(e_bank);
    for (const std::string& s : e_states) {
      auto st = ParseState(s);
      if (!st.ok()) return Fail(st.status());
      req.add_states(*st);
    }
    if (e_round) req.set_collected_round(*e_round);
    auto rep = admin::Invoke<v1::ListEpisodesReply>(b, "ListEpisodes", req, true);
    if (!rep.ok()) return Fail(rep.status());
    if (g.json_output) {
      print_json(*rep);
      return 0;
    }
    std::map<std::string, int> counts;
    std::printf("%-8s %-28s %-6s %-10s %-8s %-7s %-8s %s\n", "episode", "task", "round", "state", "outcome", "steps",
                "trace", "note");
    for (const v1::Episode& e : rep->episodes()) {
      // A truncated episode keeps its label but is never stacked: it is listed as such.
      const std::string state = e.unfinished()                                               ? "unfinished"
                                : e.truncated() && e.state() == v1::EPISODE_STATE_LABELED ? "truncated"
                                                                                           : StateName(e.state());
      ++counts[state];
      const std::string note = e.truncated() && e.reason().empty() ? "truncated: " + e.truncated_reason() : e.reason();
      std::printf("%-8lld %-28s %-6lld %-10s %-8s %-7lld %-8s %s\n", static_cast<long long>(e.episode_id()),
                  e.task().c_str(), static_cast<long long>(e.collected_round()), state.c_str(),
                  e.has_success() ? (e.success() ? "success" : "failure") : "-", static_cast<long long>(e.length()),
                  e.trace_id() ? std::to_string(e.trace_id()).c_str() : "-", note.c_str());
    }
    std::printf("%d episodes:", rep->episodes_size());
    for (const auto& [s, n] : counts) std::printf(" %d %s", n, s.c_str());
    std::printf("\n");
    return 0;
  }

  if (label->parsed()) {
    if (!l_success && !l_failure) return Fail(Status::InvalidArgument("label needs --success or --failure"));
    v1::FinishEpisodeRequest req;
    req.set_episode_id(l_episode);
    req.set_success(l_success);
    req.set_metadata_json(l_meta);
    req.set_relabel(l_relabel);
    auto rep = admin::Invoke<v1::FinishEpisodeReply>(b, "FinishEpisode", req, true);
    if (!rep.ok()) return Fail(rep.status());
    if (g.json_output) {
      print_json(*rep);
    } else {
      std::printf("episode %lld (%s, %lld steps) labeled %s\n", l_episode, rep->episode().task().c_str(),
                  static_cast<long long>(rep->episode().length()), l_success ? "success" : "failure");
    }
    return 0;
  }

  if (stack->parsed()) {
    auto rule = ParseRule(s_rule);
    if (!rule.ok()) return Fail(rule.status());
    v1::StackRoundRequest req;
    req.set_bank(s_bank);
    req.set_rule(*rule);
    req.set_dry_run(s_dry);
    if (s_expected) req.set_expected_round(*s_expected);
    if (s_m) req.mutable_alignment()->set_vote_neighbors(*s_m);
    if (s_alpha) req.mutable_alignment()->set_runtime_blend(*s_alpha);
    if (s_delta) req.mutable_alignment()->set_runtime_clip(*s_delta);
    if (s_fmax) req.mutable_alignment()->set_max_forward_factor(*s_fmax);
    if (s_landmarks) req.mutable_alignment()->set_gripper_landmarks(true);
    auto rep = admin::Invoke<v1::StackRoundReply>(b, "StackRound", req, s_dry);
    if (!rep.ok()) return Fail(rep.status());
    if (g.json_output) {
      print_json(*rep);
      return 0;
    }
    int admitted = 0;
    std::printf("%s round %lld from the episodes of round %lld (rule %s)\n", rep->committed() ? "stacked" : "dry run:",
                static_cast<long long>(rep->round()), static_cast<long long>(rep->from_round()), s_rule.c_str());
    std::printf("%-8s %-28s %-8s %-9s %-7s %-10s %-6s %s\n", "episode", "task", "outcome", "admitted", "steps",
                "normalized", "final", "reason");
    for (const v1::StackedEpisode& e : rep->episodes()) {
      admitted += e.admitted() ? 1 : 0;
      std::printf("%-8lld %-28s %-8s %-9s %-7lld %-10s %-6s %s\n", static_cast<long long>(e.episode_id()),
                  e.task().c_str(), e.success() ? "success" : "failure", e.admitted() ? "yes" : "no",
                  static_cast<long long>(e.length()),
                  e.admitted() ? std::to_string(e.normalized_length()).c_str() : "-",
                  e.admitted() ? (std::to_string(e.final_progress()).substr(0, 4)).c_str() : "-", e.reason().c_str());
    }
    std::printf("%d of %d labeled episodes %s; %lld truncated (never admitted); %lld still recording (not stacked; "
                "kept); %lld labeled under older rounds\n",
                admitted, rep->episodes_size(), rep->committed() ? "admitted" : "would be admitted",
                static_cast<long long>(rep->truncated()), static_cast<long long>(rep->still_recording()),
                static_cast<long long>(rep->stale_labeled()));
    return 0;
  }

  if (rounds->parsed() || stats->parsed()) {
    v1::GetInfoRequest req;
    req.set_bank(rounds->parsed() ? r_bank : st_bank);
    auto rep = admin::Invoke<v1::GetInfoReply>(b, "GetInfo", req, true);
    if (!rep.ok()) return Fail(rep.status());
    if (g.json_output) {
      print_json(*rep);
      return 0;
    }
    for (const v1::BankInfo& info : rep->banks()) {
      if (stats->parsed()) PrintBank(info);
      if (rounds->parsed()) {
        std::printf("%-6s %-20s %-8s %-8s %s\n", "round", "committed (UTC)", "success", "failure", "");
        for (const v1::RoundInfo& r : info.rounds()) {
          char when[32] = "-";
          const std::time_t t = static_cast<std::time_t>(r.created_unix_s());
          std::strftime(when, sizeof(when), "%Y-%m-%d %H:%M:%S", std::gmtime(&t));
          std::string note;
          if (info.has_pinned_round() && info.pinned_round() == r.round()) note += "pinned ";
          if (r.round() == info.latest_round()) note += "latest ";
          if (!info.parent().empty() && r.round() <= info.fork_round()) note += "(from " + info.parent() + ")";
          std::printf("%-6lld %-20s %-8lld %-8lld %s\n", static_cast<long long>(r.round()), when,
                      static_cast<long long>(r.traces().success()), static_cast<long long>(r.traces().failure()),
                      note.c_str());
        }
      }
    }
    if (stats->parsed() && g.db.empty()) {
      auto s = admin::Invoke<v1::GetStatsReply>(b, "GetStats", v1::GetStatsRequest(), true);
      if (!s.ok()) return Fail(s.status());
      std::printf("server: up %llu s, %lld open sessions\n", static_cast<unsigned long long>(s->uptime_s()),
                  static_cast<long long>(s->open_sessions()));
      for (const v1::MethodStats& m : s->methods()) {
        if (m.requests() == 0) continue;
        std::uint64_t errors = 0;
        for (const auto& [code, n] : m.errors_by_code()) errors += n;
        std::printf("  %-40s %8llu requests %6llu errors  p50 %.2f ms  p99 %.2f ms\n", m.method().c_str(),
                    static_cast<unsigned long long>(m.requests()), static_cast<unsigned long long>(errors), m.p50_ms(),
                    m.p99_ms());
      }
    }
    return 0;
  }

  if (pin->parsed() || unpin->parsed()) {
    v1::PinRoundRequest req;
    req.set_bank(pin->parsed() ? p_bank : u_bank);
    if (pin->parsed()) req.set_round(p_round);
    auto rep = admin::Invoke<v1::PinRoundReply>(b, "PinRound", req, true);
    if (!rep.ok()) return Fail(rep.status());
    g.json_output ? print_json(*rep) : PrintBank(rep->bank());
    return 0;
  }

  if (fork->parsed()) {
    v1::ForkBankRequest req;
    req.set_bank(f_bank);
    if (f_round) req.set_round(*f_round);
    req.set_new_name(f_name);
    auto rep = admin::Invoke<v1::ForkBankReply>(b, "ForkBank", req, false);
    if (!rep.ok()) return Fail(rep.status());
    g.json_output ? print_json(*rep) : PrintBank(rep->bank());
    return 0;
  }

  if (exp->parsed()) {
    if (x_traces.empty() == !x_round.has_value()) {
      return Fail(Status::InvalidArgument("export needs either --trace IDs or --round R"));
    }
    v1::ExportTracesRequest req;
    req.set_bank(x_bank);
    for (long long id : x_traces) req.add_trace_ids(id);
    if (x_round) req.set_round(*x_round);
    Result<v1::ExportTracesReply> rep = Status::Internal("not called");
    {
      traceflow::console::ProgressLine fetching("export: reading traces from " + b.Describe(), 0, AdminProgress(g));
      traceflow::console::ProgressTicker ticker(fetching);  // one call: only the elapsed time is known
      rep = admin::Invoke<v1::ExportTracesReply>(b, "ExportTraces", req, true);
    }
    if (!rep.ok()) return Fail(rep.status());
    std::vector<bank::StoredTrace> traces;
    for (const v1::StoredTrace& s : rep->traces()) {
      auto t = DecodeStored(s);
      if (!t.ok()) return Fail(t.status());
      traces.push_back(std::move(t).value());
    }
    admin::Hdf5ExportOptions o;
    o.overwrite = x_overwrite;
    traceflow::console::ProgressOptions shown = AdminProgress(g);
    shown.second_unit = "steps";
    traceflow::console::ProgressLine writing("writing " + x_out, traces.size(), shown);
    o.progress = [&](std::size_t done, std::size_t) {
      writing.Add(1, static_cast<std::size_t>(traces[done - 1].data.length));
    };
    const Status written = admin::WriteHdf5Traces(x_out, traces, o);
    writing.Finish();
    if (!written.ok()) return Fail(written);
    std::printf("exported %zu traces to %s\n", traces.size(), x_out.c_str());
    return 0;
  }

  if (backup->parsed()) {
    v1::BackupRequest req;
    req.set_path(b_out);
    auto rep = admin::Invoke<v1::BackupReply>(b, "Backup", req, false);
    if (!rep.ok()) return Fail(rep.status());
    std::printf("backup of %s written to %s (%lld bytes)\n", b.Describe().c_str(), b_out.c_str(),
                static_cast<long long>(rep->bytes()));
    return 0;
  }

  if (verify->parsed()) {
    Result<v1::VerifyReply> rep = Status::Internal("not called");
    {
      traceflow::console::ProgressLine checking("verify " + b.Describe(), 0, AdminProgress(g));
      traceflow::console::ProgressTicker ticker(checking);  // one call: only the elapsed time is known
      rep = admin::Invoke<v1::VerifyReply>(b, "Verify", v1::VerifyRequest(), true);
    }
    if (!rep.ok()) return Fail(rep.status());
    if (g.json_output) {
      print_json(*rep);
    } else {
      std::printf("verified %lld banks, %lld traces, %lld episodes: %s\n", static_cast<long long>(rep->banks()),
                  static_cast<long long>(rep->traces()), static_cast<long long>(rep->episodes()),
                  rep->ok() ? "ok" : "PROBLEMS");
      for (const std::string& p : rep->problems()) std::printf("  %s\n", p.c_str());
    }
    return rep->ok() ? 0 : 1;
  }
  return 2;
}
