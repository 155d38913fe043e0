#include "storage/status.hpp"

namespace qualm::storage {

const std::string& Status::message() const {
  static const std::string kOk = "OK";
  return message_ ? *message_ : kOk;
}

}  // namespace qualm::storage
