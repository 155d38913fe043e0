#include "base/progress.hpp"

#include "base/time.hpp"

#include <unistd.h>

namespace qualm::base {

Progress::Progress(std::string label, std::int64_t total, ProgressOptions options,
                   std::int64_t already)
    : label_(std::move(label)),
      total_(total),
      already_(already),
      done_(already),
      options_(options),
      terminal_(options.terminal >= 0 ? options.terminal == 1
                                      : ::isatty(::fileno(options.stream)) == 1),
      start_(std::chrono::steady_clock::now()),
      last_draw_(start_) {
  if (total_ > 0) last_tenth_ = done_ * 10 / total_;
}

Progress::~Progress() { finish(); }

void Progress::advance(std::int64_t n, const std::string& note) {
  std::lock_guard lock(mutex_);
  if (finished_) return;
  done_ += n;
  if (!note.empty()) note_ = note;
  draw(false);
}

void Progress::note(const std::string& note) {
  std::lock_guard lock(mutex_);
  note_ = note;
}

void Progress::finish() {
  std::lock_guard lock(mutex_);
  if (finished_) return;
  finished_ = true;
  draw(true);
}

std::int64_t Progress::done() const {
  std::lock_guard lock(mutex_);
  return done_;
}

double Progress::elapsed_s() const {
  return std::chrono::duration<double>(std::chrono::steady_clock::now() - start_).count();
}

void Progress::draw(bool final) {
  if (options_.quiet) return;
  const auto now = std::chrono::steady_clock::now();
  const double since_draw = std::chrono::duration<double>(now - last_draw_).count();
  const std::int64_t tenth = total_ > 0 ? done_ * 10 / total_ : 0;
  if (!final) {
    if (terminal_ && since_draw < 0.1) return;
    if (!terminal_ && since_draw < options_.line_period_s && tenth == last_tenth_) return;
  }
  last_draw_ = now;
  last_tenth_ = tenth;

  const double elapsed = std::chrono::duration<double>(now - start_).count();
  const std::int64_t fresh = done_ - already_;
  std::string line = label_ + ": ";
  if (total_ > 0) {
    if (terminal_) {
      constexpr int kWidth = 30;
      const int filled = int(std::min<std::int64_t>(kWidth, kWidth * done_ / total_));
      line += "[" + std::string(filled, '#') + std::string(kWidth - filled, '.') + "] ";
    }
    line += std::to_string(done_) + "/" + std::to_string(total_);
  } else {
    line += std::to_string(done_);
  }
  if (!note_.empty()) line += "  " + note_;
  line += "  " + format_duration(elapsed);
  if (final) {
    line += " in all";
  } else if (total_ > 0 && fresh > 0) {
    line += ", ETA " + format_duration(elapsed / double(fresh) * double(total_ - done_));
  }
  // On a terminal the line is redrawn in place; "\x1b[K" clears what a longer one left.
  if (terminal_)
    std::fprintf(options_.stream, "\r%s\x1b[K%s", line.c_str(), final ? "\n" : "");
  else
    std::fprintf(options_.stream, "%s\n", line.c_str());
  std::fflush(options_.stream);
}

}  // namespace qualm::base
