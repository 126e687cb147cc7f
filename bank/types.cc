#include "bank/types.h"

#include <string>

namespace traceflow::bank {

Status ValidateTaskName(std::string_view task) {
  if (task.empty()) return Status::InvalidArgument("task name is empty");
  if (task.size() > kMaxTaskNameBytes) {
    return Status::InvalidArgument("task name has " + std::to_string(task.size()) + " bytes, more than " +
                                   std::to_string(kMaxTaskNameBytes));
  }
  for (const char ch : task) {
    const auto c = static_cast<unsigned char>(ch);
    if (c < 0x20 || c == 0x7f) return Status::InvalidArgument("task name holds a control character");
  }
  return Status::Ok();
}

Status ValidateMetadataSize(std::string_view metadata_json) {
  if (metadata_json.size() <= kMaxMetadataBytes) return Status::Ok();
  return Status::InvalidArgument("metadata_json has " + std::to_string(metadata_json.size()) +
                                 " bytes, more than " + std::to_string(kMaxMetadataBytes));
}

}  // namespace traceflow::bank
