// WriteRandomHead (declared in vlm_features.h): the packing mock's frozen random retrieval
// head as a safetensors file. Kept apart from the encoder, which needs nothing from the bank
// (traceflow_mock_vlm, linked into the Python extension without the bank).
#include <cmath>
#include <map>
#include <string>

#include "bank/retrieval_head.h"
#include "bank/safetensors.h"
#include "sim/packing_mock/random.h"
#include "sim/packing_mock/vlm_features.h"

namespace traceflow::mock {

Status WriteRandomHead(const std::string& path, const RandomHeadConfig& config) {
  if (config.in_dim < 1 || config.hidden_dim < 1 || config.out_dim < 1) {
    return Status::InvalidArgument("WriteRandomHead: dimensions must be >= 1");
  }
  if (!std::isfinite(config.gain) || config.gain <= 0.0) {
    return Status::InvalidArgument("WriteRandomHead: gain must be finite and > 0");
  }
  Rng rng(DeriveSeed({config.seed, 0x4EADu}));
  std::map<std::string, bank::FloatTensor> tensors;
  const auto layer = [&](const std::string& name, int out, int in) {
    bank::FloatTensor w;
    w.shape = {out, in};
    w.values.resize(static_cast<std::size_t>(out) * static_cast<std::size_t>(in));
    const double scale = config.gain / std::sqrt(static_cast<double>(in));
    for (float& x : w.values) x = static_cast<float>(scale * rng.Normal());
    bank::FloatTensor b;
    b.shape = {out};
    b.values.assign(static_cast<std::size_t>(out), 0.0f);
    tensors[name + ".weight"] = std::move(w);
    tensors[name + ".bias"] = std::move(b);
  };
  layer("fc1", config.hidden_dim, config.in_dim);
  layer("fc2", config.hidden_dim, config.hidden_dim);
  layer("fc3", config.out_dim, config.hidden_dim);
  bank::HeadArch arch;
  arch.input = bank::HeadInputKind::kS;
  arch.gelu = bank::GeluVariant::kErf;
  arch.state_dim = config.in_dim;
  return bank::WriteSafetensors(path, tensors, bank::HeadMetadata(arch));
}

}  // namespace traceflow::mock
