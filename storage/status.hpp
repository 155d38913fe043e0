// Status: the result of a storage or I/O operation (LevelDB-style). Cheap to copy;
// `ok()` or a message that says what failed and where.
#pragma once

#include <optional>
#include <string>
#include <utility>

namespace qualm::storage {

class Status {
 public:
  Status() = default;  // OK
  static Status Ok() { return {}; }
  static Status Error(std::string message) { return Status(std::move(message)); }

  bool ok() const { return !message_; }
  explicit operator bool() const { return ok(); }
  /// "OK" or the error message.
  const std::string& message() const;

 private:
  explicit Status(std::string message) : message_(std::move(message)) {}
  std::optional<std::string> message_;
};

/// A value or the Status that says why there is none.
template <typename T>
class Result {
 public:
  Result(T value) : value_(std::move(value)) {}          // NOLINT: implicit by design
  Result(Status status) : status_(std::move(status)) {}  // NOLINT
  bool ok() const { return value_.has_value(); }
  const Status& status() const { return status_; }
  T& value() & { return *value_; }
  T value() && { return std::move(*value_); }  // by value: safe on temporaries
  const T& value() const& { return *value_; }
  T* operator->() { return &*value_; }

 private:
  std::optional<T> value_;
  Status status_;
};

}  // namespace qualm::storage
