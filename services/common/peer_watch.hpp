// Ends a service whose secure participant is stuck with a peer, so that its supervisor
// (a systemd unit's Restart=on-failure, `qualm demo`) starts it again with a new
// participant: Fast DDS 2.9 now and then leaves a pair of secure participants
// authenticated but never matched, with no error on either side, and only a new
// participant (a new handshake) clears it (Participant::stalled_peers). A thread checks
// every 2 s; without DDS Security it does nothing.
// Thread-safety: construct and destroy on one thread; tripped() from any thread.
#pragma once

#include "services/common/dds.hpp"

#include <spdlog/spdlog.h>

#include <atomic>
#include <chrono>
#include <condition_variable>
#include <functional>
#include <mutex>
#include <string>
#include <thread>

namespace qualm::dds {

/// The exit status of a service that stopped to join again (EX_TEMPFAIL).
inline constexpr int kExitRejoin = 75;

class StalledPeerWatch {
 public:
  /// Calls `stop` (once, from the watch's thread) when a peer has been stalled `after`:
  /// authenticated peers exchange their endpoints within about a second, so 15 s leaves
  /// a loaded machine room before a restart.
  StalledPeerWatch(const Participant& participant, std::function<void()> stop,
                   std::chrono::seconds after = std::chrono::seconds(15)) {
    if (!participant.secure()) return;
    thread_ = std::thread([this, &participant, stop = std::move(stop), after] {
      std::unique_lock lock(mutex_);
      while (!done_) {
        wake_.wait_for(lock, std::chrono::seconds(2));
        if (done_) break;
        const auto peers = participant.stalled_peers(after);
        if (peers.empty()) continue;
        spdlog::error(
            "dds: secure peer {} authenticated {} s ago without one endpoint exchanged (a "
            "Fast DDS 2.9 stall); stopping so that this service joins again with a new "
            "participant (exit status {})",
            peers.front(), after.count(), kExitRejoin);
        tripped_ = true;
        lock.unlock();
        stop();
        return;
      }
    });
  }
  ~StalledPeerWatch() {
    {
      std::lock_guard lock(mutex_);
      done_ = true;
    }
    wake_.notify_all();
    if (thread_.joinable()) thread_.join();
  }
  StalledPeerWatch(const StalledPeerWatch&) = delete;
  StalledPeerWatch& operator=(const StalledPeerWatch&) = delete;

  /// True once the watch stopped the service for a stalled peer.
  bool tripped() const { return tripped_; }

 private:
  std::mutex mutex_;
  std::condition_variable wake_;
  bool done_ = false;
  std::atomic<bool> tripped_{false};
  std::thread thread_;
};

}  // namespace qualm::dds
