#include "base/time.hpp"

#include <chrono>
#include <climits>
#include <cmath>
#include <cstdio>
#include <ctime>
#include <regex>

namespace qualm::base {
namespace {

constexpr std::int64_t kSecond = 1'000'000'000;

// The value as a message quotes it: at most 40 characters of it.
std::string quoted(const std::string& text) {
  return "'" + (text.size() > 40 ? text.substr(0, 40) + "..." : text) + "'";
}

[[noreturn]] void refuse(const std::string& text) {
  throw std::invalid_argument(
      quoted(text) +
      " is not a time: use a duration ago (90s, 30m, 1h, 2d, 1w) or ISO 8601 "
      "(2026-12-20, 2026-12-20T01:02:03Z, 2026-12-20T01:02+01:00)");
}

// "30m" -> nanoseconds, or -1 when `text` is not a duration.
std::int64_t duration_ns(const std::string& text) {
  static const std::regex form(R"(^\s*([0-9]+(?:\.[0-9]+)?)\s*(ms|s|m|min|h|d|w)\s*$)");
  std::smatch m;
  if (!std::regex_match(text, m, form)) return -1;
  const double value = std::stod(m[1]);
  const std::string unit = m[2];
  const double seconds = unit == "ms"                   ? 1e-3
                         : unit == "s"                  ? 1
                         : unit == "m" || unit == "min" ? 60
                         : unit == "h"                  ? 3600
                         : unit == "d"                  ? 86400
                                                        : 7 * 86400;
  const double ns = value * seconds * double(kSecond);
  // Beyond ~292 years an int64 of nanoseconds overflows; nobody means that.
  if (!(ns < 9.0e18)) throw std::invalid_argument(quoted(text) + " is too long ago");
  return std::int64_t(ns);
}

}  // namespace

std::int64_t now_ns() {
  return std::chrono::duration_cast<std::chrono::nanoseconds>(
             std::chrono::system_clock::now().time_since_epoch())
      .count();
}

std::int64_t parse_time(const std::string& text, std::int64_t now, bool local) {
  if (const std::int64_t ago = duration_ns(text); ago >= 0) return now - ago;

  static const std::regex iso(
      R"(^\s*([0-9]{4})-([0-9]{2})-([0-9]{2}))"                                 // date
      R"((?:[T ]([0-9]{2}):([0-9]{2})(?::([0-9]{2})(?:[.,]([0-9]{1,9}))?)?)?)"  // time
      R"(\s*(Z|[+-][0-9]{2}(?::?[0-9]{2})?)?\s*$)");                            // zone
  std::smatch m;
  if (!std::regex_match(text, m, iso)) refuse(text);
  std::tm tm{};
  tm.tm_year = std::stoi(m[1]) - 1900;
  tm.tm_mon = std::stoi(m[2]) - 1;
  tm.tm_mday = std::stoi(m[3]);
  tm.tm_hour = m[4].matched ? std::stoi(m[4]) : 0;
  tm.tm_min = m[5].matched ? std::stoi(m[5]) : 0;
  tm.tm_sec = m[6].matched ? std::stoi(m[6]) : 0;
  if (tm.tm_mon > 11 || tm.tm_mday < 1 || tm.tm_mday > 31 || tm.tm_hour > 23 || tm.tm_min > 59 ||
      tm.tm_sec > 60)
    refuse(text);
  const std::tm asked = tm;
  std::time_t seconds = 0;
  const std::string zone = m[8];
  if (zone.empty() && local) {
    tm.tm_isdst = -1;
    seconds = std::mktime(&tm);
  } else {
    seconds = timegm(&tm);
    if (!zone.empty() && zone != "Z") {
      const int hours = std::stoi(zone.substr(1, 2));
      const std::string rest = zone.size() > 3 ? zone.substr(zone.size() - 2) : "0";
      const int offset = hours * 3600 + std::stoi(rest) * 60;
      if (hours > 23) refuse(text);
      seconds -= zone[0] == '+' ? offset : -offset;
    }
  }
  // timegm / mktime normalise 2026-02-31 into March: a date that moved was not a date.
  if (tm.tm_mday != asked.tm_mday || tm.tm_mon != asked.tm_mon) refuse(text);
  // int64 nanoseconds end in 2262 and start in 1677.
  if (seconds > std::time_t(INT64_MAX / kSecond) - 1 ||
      seconds < std::time_t(INT64_MIN / kSecond) + 1)
    throw std::invalid_argument(quoted(text) +
                                " is outside 1678..2261, the years Qualm's nanosecond times hold");
  std::int64_t ns = std::int64_t(seconds) * kSecond;
  if (m[7].matched) {
    std::string fraction = m[7];
    fraction.resize(9, '0');
    ns += std::stoll(fraction);
  }
  return ns;
}

std::string format_time(std::int64_t ns, bool local) {
  if (ns <= 0) return "";
  const std::time_t seconds = std::time_t(ns / kSecond);
  std::tm tm{};
  char buf[40];
  if (local) {
    localtime_r(&seconds, &tm);
    std::strftime(buf, sizeof buf, "%Y-%m-%dT%H:%M:%S%z", &tm);
    // strftime's %z is +0100; ISO 8601's extended form is +01:00.
    std::string s = buf;
    if (s.size() >= 5) s.insert(s.size() - 2, ":");
    return s;
  }
  gmtime_r(&seconds, &tm);
  std::strftime(buf, sizeof buf, "%Y-%m-%dT%H:%M:%SZ", &tm);
  return buf;
}

std::string format_duration(double seconds) {
  char buf[32];
  if (!std::isfinite(seconds) || seconds < 0) return "?";
  if (seconds < 1) {
    std::snprintf(buf, sizeof buf, "%.0fms", seconds * 1e3);
    return buf;
  }
  const auto s = std::int64_t(std::llround(seconds));
  if (s < 60)
    std::snprintf(buf, sizeof buf, "%llds", (long long)s);
  else if (s < 3600)
    std::snprintf(buf, sizeof buf, "%lldm%02llds", (long long)(s / 60), (long long)(s % 60));
  else if (s < 86400)
    std::snprintf(buf, sizeof buf, "%lldh%02lldm", (long long)(s / 3600),
                  (long long)(s % 3600 / 60));
  else
    std::snprintf(buf, sizeof buf, "%lldd%02lldh", (long long)(s / 86400),
                  (long long)(s % 86400 / 3600));
  return buf;
}

}  // namespace qualm::base
