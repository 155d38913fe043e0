#include "services/common/dispatcher.hpp"

#include <pthread.h>
#include <spdlog/spdlog.h>

#include <atomic>
#include <csignal>
#include <stdexcept>

namespace qualm::dds {
namespace fdds = eprosima::fastdds::dds;
using ReturnCode = eprosima::fastrtps::types::ReturnCode_t;

Dispatcher::Dispatcher() {
  if (wait_set_.attach_condition(stop_condition_) != ReturnCode::RETCODE_OK) {
    throw std::runtime_error("dispatcher: cannot attach the stop condition to the WaitSet");
  }
}

Dispatcher::~Dispatcher() {
  for (auto& source : sources_) wait_set_.detach_condition(*source.condition);
  wait_set_.detach_condition(stop_condition_);
}

void Dispatcher::add_condition(fdds::DataReader* reader, std::function<void()> drain) {
  if (!reader) throw std::runtime_error("dispatcher: reader is null");
  fdds::StatusCondition& condition = reader->get_statuscondition();
  if (condition.set_enabled_statuses(fdds::StatusMask::data_available()) !=
          ReturnCode::RETCODE_OK ||
      wait_set_.attach_condition(condition) != ReturnCode::RETCODE_OK) {
    throw std::runtime_error("dispatcher: cannot wait on reader of " +
                             reader->get_topicdescription()->get_name());
  }
  sources_.push_back({&condition, std::move(drain)});
}

void Dispatcher::every(std::chrono::milliseconds period, std::function<void()> task) {
  periodic_.push_back({period, std::chrono::steady_clock::now() + period, std::move(task)});
}

void Dispatcher::handler_failed(const char* topic, const char* what) {
  ++handler_errors_;
  if (logged_.size() >= 256) return;
  if (logged_.insert({topic, what}).second) {
    spdlog::error(
        "dispatcher: a handler of {} threw: {} (sample skipped; logged once per "
        "topic and message)",
        topic, what);
  }
}

void Dispatcher::run() {
  using clock = std::chrono::steady_clock;
  fdds::ConditionSeq active;
  while (!stopped_) {
    // Sleep until data, stop, or the next periodic task is due (at most 1 s).
    auto timeout = std::chrono::milliseconds(1000);
    const auto now = clock::now();
    for (const auto& p : periodic_) {
      timeout = std::min(timeout, std::chrono::duration_cast<std::chrono::milliseconds>(
                                      std::max(p.next - now, clock::duration::zero())));
    }
    const auto ns = std::chrono::nanoseconds(timeout).count();
    const ReturnCode rc = wait_set_.wait(
        active,
        eprosima::fastrtps::Duration_t(int32_t(ns / 1000000000), uint32_t(ns % 1000000000)));
    if (rc != ReturnCode::RETCODE_OK && rc != ReturnCode::RETCODE_TIMEOUT) {
      throw std::runtime_error("dispatcher: WaitSet::wait failed");
    }
    if (stopped_) break;
    // Drain every reader, whichever condition woke us: taking from an empty reader is
    // cheap, and this keeps one busy topic from starving the others.
    for (auto& source : sources_) source.drain();
    const auto after = clock::now();
    for (auto& p : periodic_) {
      if (after >= p.next) {
        try {
          p.task();
        } catch (const std::exception& e) {
          handler_failed("a periodic task", e.what());
        }
        p.next = after + p.period;
      }
    }
  }
}

void Dispatcher::stop() {
  stopped_ = true;
  if (stop_condition_.set_trigger_value(true) != ReturnCode::RETCODE_OK) {
    spdlog::warn("dispatcher: could not trigger the stop condition");
  }
}

namespace {

// The watcher thread, for forward_to_watcher (set before the handler is installed).
pthread_t g_watcher;
std::atomic<bool> g_watcher_set{false};

// A thread that started before main() blocked the signals never blocked them: shared
// libraries start thread pools while they load (OpenBLAS, which OpenCV's LAPACK pulls in
// where it is installed, starts its threads then). The kernel may hand SIGINT to such a
// thread; without a handler that killed the process instead of stopping it cleanly. This
// handler forwards the signal to the watcher, which takes it in sigwait. pthread_kill is
// async-signal-safe (POSIX.1-2008), and so is a lock-free atomic load.
extern "C" void forward_to_watcher(int signal) {
  if (g_watcher_set.load(std::memory_order_acquire)) pthread_kill(g_watcher, signal);
}

}  // namespace

StopOnSignals::StopOnSignals() {
  sigset_t set;
  sigemptyset(&set);
  sigaddset(&set, SIGINT);
  sigaddset(&set, SIGTERM);
  if (pthread_sigmask(SIG_BLOCK, &set, nullptr) != 0) {
    throw std::runtime_error("cannot block SIGINT/SIGTERM");
  }
  watcher_ = std::thread([this, set] {
    int signal = 0;
    if (sigwait(&set, &signal) != 0 || closing_) return;
    std::lock_guard lock(mutex_);
    received_ = signal;
    if (stop_) stop_();
  });
  g_watcher = watcher_.native_handle();
  g_watcher_set.store(true, std::memory_order_release);
  struct sigaction forward {};
  forward.sa_handler = forward_to_watcher;
  sigemptyset(&forward.sa_mask);
  forward.sa_flags = SA_RESTART;
  sigaction(SIGINT, &forward, nullptr);
  sigaction(SIGTERM, &forward, nullptr);
}

StopOnSignals::Binding StopOnSignals::stop_with(std::function<void()> stop) {
  std::lock_guard lock(mutex_);
  stop_ = std::move(stop);
  if (received_ && stop_) stop_();  // the signal came before the service existed
  return Binding(this);
}

StopOnSignals::Binding::~Binding() {
  std::lock_guard lock(owner_->mutex_);
  owner_->stop_ = nullptr;
}

StopOnSignals::~StopOnSignals() {
  closing_ = true;
  struct sigaction plain {};
  plain.sa_handler = SIG_DFL;
  sigemptyset(&plain.sa_mask);
  sigaction(SIGINT, &plain, nullptr);
  sigaction(SIGTERM, &plain, nullptr);
  g_watcher_set.store(false, std::memory_order_release);
  // Wake the watcher if no signal came: a signal sent to that thread alone, which it
  // takes in sigwait and ignores because closing_ is set.
  if (watcher_.joinable()) {
    if (received_ == 0) pthread_kill(watcher_.native_handle(), SIGTERM);
    watcher_.join();
  }
}

}  // namespace qualm::dds
