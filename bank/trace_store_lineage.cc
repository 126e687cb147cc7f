// TraceStore: pinning a bank to a round and forking a bank at a round (the lineage a
// fork sees is Impl::Lineage).
#include "bank/trace_store_impl.h"

namespace traceflow::bank {

// ---- Pinning and forking ------------------------------------------------------------

Status TraceStore::PinRound(const std::string& bank, std::optional<std::int64_t> round) {
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  if (round.has_value()) {
    if (*round == kLatestRound) return Status::InvalidArgument("pin a committed round, not 'latest'");
    TF_RETURN_IF_ERROR(impl_->CheckRound(b, *round));
  }
  TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlSetPin));
  q->Bind(1, b.bank_id);
  if (round.has_value()) {
    q->Bind(2, *round);
  } else {
    q->BindNull(2);
  }
  TF_RETURN_IF_ERROR(q->Run());
  TF_RETURN_IF_ERROR(impl_->db->AnnounceChange());
  return txn.Commit();
}

Status TraceStore::ForkBank(const std::string& bank, std::int64_t round, const std::string& new_name) {
  TF_RETURN_IF_ERROR(ValidateBankName(new_name));
  std::lock_guard lock(impl_->mu);
  TF_ASSIGN_OR_RETURN(Txn txn, Txn::Begin(*impl_->db, Txn::Kind::kWrite));
  TF_ASSIGN_OR_RETURN(BankRow b, impl_->LoadBank(bank));
  if (round == kLatestRound) {
    TF_ASSIGN_OR_RETURN(round, impl_->LastRound(b.bank_id));
  }
  TF_RETURN_IF_ERROR(impl_->CheckRound(b, round));
  {
    auto existing = impl_->LoadBank(new_name);
    if (existing.ok()) return Status::AlreadyExists("bank '" + new_name + "' exists");
    if (existing.status().code() != StatusCode::kNotFound) return existing.status();
  }
  std::int64_t fork_id = 0;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertFork));
    q->Bind(1, new_name)
        .Bind(2, std::int64_t{b.info.key_dim})
        .Bind(3, std::int64_t{b.info.action_dim})
        .Bind(4, std::int64_t{b.info.anchor_stride})
        .Bind(5, std::int64_t{b.info.head_input_dim});
    if (b.info.head_fingerprint.empty()) {
      q->BindNull(6);
    } else {
      q->Bind(6, b.info.head_fingerprint);
    }
    q->Bind(7, b.bank_id).Bind(8, round);
    TF_RETURN_IF_ERROR(q->Run());
    TF_ASSIGN_OR_RETURN(fork_id, impl_->db->LastInsertId());
  }
  // The fork's rounds 0..round are the parent's: same numbers and commit times.
  std::vector<std::pair<std::int64_t, std::int64_t>> rounds;
  {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlRoundsOf));
    q->Bind(1, b.bank_id);
    for (;;) {
      TF_ASSIGN_OR_RETURN(bool row, q->Step());
      if (!row) break;
      if (q->Int(0) <= round) rounds.emplace_back(q->Int(0), q->Int(1));
    }
  }
  for (const auto& [r, created] : rounds) {
    TF_ASSIGN_OR_RETURN(auto q, impl_->Use(kSqlInsertRoundAt));
    q->Bind(1, fork_id).Bind(2, r).Bind(3, created);
    TF_RETURN_IF_ERROR(q->Run());
  }
  TF_RETURN_IF_ERROR(impl_->db->AnnounceChange());
  return txn.Commit();
}

}  // namespace traceflow::bank
