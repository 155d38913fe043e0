#include "services/common/topics.hpp"

#include <chrono>

namespace qualm::dds {

std::uint64_t now_ns() {
  return std::uint64_t(std::chrono::duration_cast<std::chrono::nanoseconds>(
                           std::chrono::system_clock::now().time_since_epoch())
                           .count());
}

const char* outcome_name(topics::Outcome outcome) {
  switch (outcome) {
    case topics::OUTCOME_SUCCESS:
      return "success";
    case topics::OUTCOME_FAILURE:
      return "failure";
    case topics::OUTCOME_ABORTED:
      return "aborted";
    case topics::OUTCOME_NONE:
      break;
  }
  return "none";
}

}  // namespace qualm::dds
