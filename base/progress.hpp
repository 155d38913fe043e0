// One progress reporter for long work (evaluation, datasets, training), on stderr:
//
//   base::Progress progress("eval", specs.size(), {.quiet = o.quiet});
//   ... progress.advance("312/400 ok");     // from any thread
//   progress.finish();
//
// On a terminal it redraws one line (bar, count, elapsed, ETA) at most 10 times a second;
// into a file or pipe it writes a plain line at most every 30 s and at each tenth of the
// work, so a log holds a readable history instead of hundreds of carriage returns.
// `quiet` writes nothing. Thread-safety: advance() and finish() may be called from any
// thread (one mutex).
#pragma once

#include <chrono>
#include <cstdint>
#include <cstdio>
#include <mutex>
#include <string>

namespace qualm::base {

struct ProgressOptions {
  bool quiet = false;
  std::FILE* stream = stderr;
  /// Whether `stream` is a terminal; tests force one or the other.
  int terminal = -1;          // -1 ask, 0 no, 1 yes
  double line_period_s = 30;  // plain lines at most this often (plus each tenth)
};

class Progress {
 public:
  /// `label` starts every line ("qualm eval"); `total` units of work (0: unknown).
  /// `already` units were done before this run (a resumed run): they count as done but
  /// not in the rate.
  Progress(std::string label, std::int64_t total, ProgressOptions options = {},
           std::int64_t already = 0);
  ~Progress();
  Progress(const Progress&) = delete;
  Progress& operator=(const Progress&) = delete;

  /// `n` more units done; `note` (e.g. "87% success") is shown after the count.
  void advance(std::int64_t n = 1, const std::string& note = "");
  /// Sets the note without advancing.
  void note(const std::string& note);
  /// The last line (always written unless quiet), ending the terminal's line. Idempotent.
  void finish();

  std::int64_t done() const;
  double elapsed_s() const;

 private:
  void draw(bool final);  // with mutex_ held

  std::string label_;
  std::int64_t total_, already_, done_;
  ProgressOptions options_;
  bool terminal_;
  std::chrono::steady_clock::time_point start_, last_draw_;
  std::int64_t last_tenth_ = 0;
  std::string note_;
  bool finished_ = false;
  mutable std::mutex mutex_;
};

}  // namespace qualm::base
