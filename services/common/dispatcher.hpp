// The event loop of a service: one thread waits on a Fast DDS WaitSet for data on its
// readers, runs periodic tasks, and returns when stop() triggers the loop's
// GuardCondition. SIGINT/SIGTERM reach stop() through a StopOnSignals watcher thread,
// not a signal handler, so nothing async-signal-unsafe runs in signal context.
//
// A handler or task that throws std::exception ends only its own call: the error is
// counted, logged once per (topic, message), and the loop goes on with the next sample,
// so no sample can end a service.
//
// Thread-safety: add handlers before run(); run() on one thread; stop() from any thread.
#pragma once

#include "services/common/dds.hpp"

#include <fastdds/dds/core/condition/GuardCondition.hpp>
#include <fastdds/dds/core/condition/StatusCondition.hpp>
#include <fastdds/dds/core/condition/WaitSet.hpp>

#include <atomic>
#include <chrono>
#include <functional>
#include <mutex>
#include <set>
#include <string>
#include <thread>
#include <utility>
#include <vector>

namespace qualm::dds {

class Dispatcher {
 public:
  Dispatcher();
  ~Dispatcher();
  Dispatcher(const Dispatcher&) = delete;
  Dispatcher& operator=(const Dispatcher&) = delete;

  /// Calls `handle(sample)` on the loop thread for every sample `reader` takes.
  template <typename T>
  void on(Reader<T>& reader, std::function<void(T&)> handle) {
    Reader<T>* r = &reader;
    add_condition(reader.raw(), [this, r, handle = std::move(handle)] {
      for (T& sample : r->take()) {
        try {
          handle(sample);
        } catch (const std::exception& e) {
          handler_failed(TopicTraits<T>::name, e.what());
        }
      }
    });
  }

  /// Calls `task()` on the loop thread about every `period` (first after one period).
  void every(std::chrono::milliseconds period, std::function<void()> task);

  /// Waits and dispatches until stop(). A handler's or task's std::exception is counted
  /// and logged, not propagated; run() throws only if the WaitSet itself fails.
  void run();
  /// Makes run() return after the handler in progress. Safe from any thread, any time.
  void stop();
  bool stopped() const { return stopped_.load(); }
  /// Handler and task calls that threw so far.
  std::uint64_t handler_errors() const { return handler_errors_.load(); }

 private:
  struct Source {
    eprosima::fastdds::dds::StatusCondition* condition;
    std::function<void()> drain;
  };
  struct Periodic {
    std::chrono::milliseconds period;
    std::chrono::steady_clock::time_point next;
    std::function<void()> task;
  };
  void add_condition(eprosima::fastdds::dds::DataReader* reader, std::function<void()> drain);
  void handler_failed(const char* topic, const char* what);

  eprosima::fastdds::dds::WaitSet wait_set_;
  eprosima::fastdds::dds::GuardCondition stop_condition_;
  std::vector<Source> sources_;
  std::vector<Periodic> periodic_;
  std::atomic<bool> stopped_{false};
  std::atomic<std::uint64_t> handler_errors_{0};
  std::set<std::pair<std::string, std::string>> logged_;  // (topic, message), at most 256
};

/// Blocks SIGINT and SIGTERM in the calling thread (construct it first in main(), before
/// any thread starts, so every thread inherits the mask) and waits for them on a watcher
/// thread. A thread a shared library started before main() (OpenBLAS's pool) has them
/// unblocked; a handler forwards what such a thread receives to the watcher. Once the service
/// exists, `stop_with()` says how to stop it; a signal that came earlier stops it at once, so no
/// signal is lost in between. The destructor ends the watcher.
///
///   qualm::dds::StopOnSignals signals;          // first line of main()
///   ...
///   Service service(...);
///   auto stopping = signals.stop_with([&] { service.stop(); });
///   service.run();                              // returns after SIGINT/SIGTERM
class StopOnSignals {
 public:
  StopOnSignals();
  ~StopOnSignals();
  StopOnSignals(const StopOnSignals&) = delete;
  StopOnSignals& operator=(const StopOnSignals&) = delete;

  /// While the returned object lives, a signal calls `stop` (on the watcher thread).
  class Binding {
   public:
    explicit Binding(StopOnSignals* owner) : owner_(owner) {}
    ~Binding();
    Binding(const Binding&) = delete;
    Binding& operator=(const Binding&) = delete;

   private:
    StopOnSignals* owner_;
  };
  [[nodiscard]] Binding stop_with(std::function<void()> stop);

  /// The signal that arrived (0 if none).
  int received() const { return received_.load(); }

 private:
  std::thread watcher_;
  std::atomic<bool> closing_{false};
  std::atomic<int> received_{0};
  std::mutex mutex_;  // guards stop_
  std::function<void()> stop_;
};

}  // namespace qualm::dds
