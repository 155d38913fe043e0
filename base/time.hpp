// Times for humans: what `--since` / `--until` accept and how every table prints a time.
//
//   parse_time("30m", now)                   -> now - 30 minutes
//   parse_time("2026-12-20T01:02:03Z", now)  -> that instant
//   format_time(ns)                          -> "2026-12-20T01:02:03Z"
//   format_duration(3725.0)                  -> "1h02m"
//
// Times are int64 nanoseconds since the Unix epoch, as the topics' `stamp_ns` and the
// database store them. Thread-safety: pure functions (the local time zone is read through
// localtime_r / timegm, both reentrant).
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>

namespace qualm::base {

/// Nanoseconds since the epoch, now, from the system clock.
std::int64_t now_ns();

/// A point in time from a flag value, `now_ns` being "now":
/// - a duration ago: a number with a unit, `90s`, `30m`, `1h`, `2d`, `1w` (also `1.5h`);
/// - ISO 8601: `2026-12-20`, `2026-12-20T01:02`, `2026-12-20T01:02:03`, with fractional
///   seconds, with `Z` or an offset `+01:00` / `-0500`; a space may stand for the `T`.
///   Without a zone the time is UTC, or local time when `local` is true.
/// Throws std::invalid_argument naming the accepted forms.
std::int64_t parse_time(const std::string& text, std::int64_t now_ns, bool local = false);

/// ISO 8601 to the second: UTC with `Z`, or local time with its offset (`+01:00`).
/// 0 or negative (never set) prints as "".
std::string format_time(std::int64_t ns, bool local = false);

/// A span for a reader: "850ms", "42s", "3m05s", "1h02m", "2d03h".
std::string format_duration(double seconds);

}  // namespace qualm::base
