// base/: times for humans, the table/CSV/JSON writer, the progress reporter, the
// parallel-for and the command-line conventions (exit statuses, messages).
#include "base/cli.hpp"
#include "base/parallel.hpp"
#include "base/progress.hpp"
#include "base/table.hpp"
#include "base/time.hpp"

#include <gtest/gtest.h>
#include <spdlog/spdlog.h>

#include <atomic>
#include <cstdio>
#include <sstream>
#include <stdexcept>
#include <string>
#include <thread>
#include <vector>

namespace {

using namespace qualm;

constexpr std::int64_t kSecond = 1'000'000'000;
// 2026-12-20T08:00:00Z
constexpr std::int64_t kNow = 1797753600LL * kSecond;

TEST(Time, DurationsCountBackFromNow) {
  EXPECT_EQ(base::parse_time("30m", kNow), kNow - 30 * 60 * kSecond);
  EXPECT_EQ(base::parse_time("1h", kNow), kNow - 3600 * kSecond);
  EXPECT_EQ(base::parse_time("2d", kNow), kNow - 2 * 86400 * kSecond);
  EXPECT_EQ(base::parse_time("1w", kNow), kNow - 7 * 86400 * kSecond);
  EXPECT_EQ(base::parse_time("90s", kNow), kNow - 90 * kSecond);
  EXPECT_EQ(base::parse_time("1.5h", kNow), kNow - 5400 * kSecond);
}

TEST(Time, Iso8601InEveryCommonForm) {
  EXPECT_EQ(base::parse_time("2026-12-20T08:00:00Z", 0), kNow);
  EXPECT_EQ(base::parse_time("2026-12-20T08:00Z", 0), kNow);
  EXPECT_EQ(base::parse_time("2026-12-20 08:00:00", 0), kNow);  // no zone: UTC
  EXPECT_EQ(base::parse_time("2026-12-20", 0), kNow - 8 * 3600 * kSecond);
  EXPECT_EQ(base::parse_time("2026-12-20T09:00:00+01:00", 0), kNow);
  EXPECT_EQ(base::parse_time("2026-12-20T03:00:00-0500", 0), kNow);
  EXPECT_EQ(base::parse_time("2026-12-20T08:00:00.25Z", 0), kNow + kSecond / 4);
}

TEST(Time, RefusesWhatIsNotATime) {
  for (const char* bad : {"", "yesterday", "30", "30x", "2026-13-01", "2026-02-31",
                          "2026-12-20T25:00", "2026-12-20T08:00+99:00", "-5m", "2999-01-01"}) {
    EXPECT_THROW(base::parse_time(bad, kNow), std::invalid_argument) << bad;
  }
}

TEST(Time, ARefusalQuotesAtMostFortyCharactersOfTheValue) {
  try {
    base::parse_time(std::string(5000, 'a'), kNow);
    FAIL();
  } catch (const std::invalid_argument& e) {
    EXPECT_LT(std::string(e.what()).size(), 300u);
    EXPECT_NE(std::string(e.what()).find(std::string(40, 'a') + "..."), std::string::npos);
  }
}

TEST(Time, FormatsIsoUtcAndReadsItBack) {
  EXPECT_EQ(base::format_time(kNow), "2026-12-20T08:00:00Z");
  EXPECT_EQ(base::format_time(0), "");
  const std::int64_t t = kNow + 12345 * kSecond;
  EXPECT_EQ(base::parse_time(base::format_time(t), 0), t);
  // Local time carries its offset, so it reads back to the same instant wherever it runs.
  EXPECT_EQ(base::parse_time(base::format_time(t, true), 0), t);
}

TEST(Time, DurationsForReaders) {
  EXPECT_EQ(base::format_duration(0.25), "250ms");
  EXPECT_EQ(base::format_duration(42), "42s");
  EXPECT_EQ(base::format_duration(185), "3m05s");
  EXPECT_EQ(base::format_duration(3725), "1h02m");
  EXPECT_EQ(base::format_duration(2 * 86400 + 3 * 3600), "2d03h");
  EXPECT_EQ(base::format_duration(-1), "?");
}

TEST(Table, CsvQuotesPerRfc4180) {
  EXPECT_EQ(base::csv_field("plain"), "plain");
  EXPECT_EQ(base::csv_field("a,b"), "\"a,b\"");
  EXPECT_EQ(base::csv_field("say \"hi\""), "\"say \"\"hi\"\"\"");
  EXPECT_EQ(base::csv_field("line\nbreak"), "\"line\nbreak\"");
  EXPECT_EQ(base::csv_field("carriage\rreturn"), "\"carriage\rreturn\"");
  std::ostringstream out;
  base::write_rows(out, {"id", "note"}, nlohmann::json::array({{1, "a,b"}, {2, nullptr}}),
                   base::Format::csv);
  EXPECT_EQ(out.str(), "id,note\n1,\"a,b\"\n2,\n");
}

TEST(Table, CsvKeepsEveryDigitTheTableRounds) {
  const nlohmann::json rows = nlohmann::json::array({{0.000909090909}});
  std::ostringstream csv, table;
  base::write_rows(csv, {"u"}, rows, base::Format::csv);
  base::write_rows(table, {"u"}, rows, base::Format::table);
  EXPECT_EQ(csv.str(), "u\n0.000909090909\n");
  EXPECT_EQ(table.str(), "u\n0.000909091\n");
}

TEST(Table, OneNumberFormatInTheUsualRange) {
  // Fixed notation with 6 significant digits, never 9.09e-4 beside 0.0050.
  EXPECT_EQ(base::cell_text(0.000909090909), "0.000909091");
  EXPECT_EQ(base::cell_text(0.005), "0.005");
  EXPECT_EQ(base::cell_text(123.456789), "123.457");
  EXPECT_EQ(base::cell_text(0.0), "0");
  EXPECT_EQ(base::cell_text(-2.5), "-2.5");
  EXPECT_EQ(base::cell_text(1.5e-7), "1.50000e-07");
  EXPECT_EQ(base::cell_text(nlohmann::json(7)), "7");
  EXPECT_EQ(base::cell_text(nlohmann::json(true)), "true");
  EXPECT_EQ(base::cell_text(nlohmann::json()), "");
}

TEST(Table, JsonIsAnArrayOfObjectsAndTheTableAligns) {
  const nlohmann::json rows = nlohmann::json::array({{"robot-1", 3}, {"r2", 12}});
  std::ostringstream json, table;
  base::write_rows(json, {"robot", "n"}, rows, base::Format::json);
  const auto parsed = nlohmann::json::parse(json.str());
  ASSERT_EQ(parsed.size(), 2u);
  EXPECT_EQ(parsed[1]["robot"], "r2");
  EXPECT_EQ(parsed[1]["n"], 12);
  base::write_rows(table, {"robot", "n"}, rows, base::Format::table);
  EXPECT_EQ(table.str(), "robot    n\nrobot-1  3\nr2       12\n");
  EXPECT_THROW(base::parse_format("xml"), std::invalid_argument);
}

std::string read_all(std::FILE* f) {
  std::rewind(f);
  std::string text;
  char buf[512];
  for (std::size_t n; (n = std::fread(buf, 1, sizeof buf, f)) > 0;) text.append(buf, n);
  return text;
}

TEST(Progress, IntoAFileWritesPlainLinesAtEachTenth) {
  std::FILE* f = std::tmpfile();
  ASSERT_NE(f, nullptr);
  {
    base::Progress p("qualm eval", 100, {.stream = f, .terminal = 0, .line_period_s = 1e9});
    for (int i = 0; i < 100; ++i) p.advance(1, "ok");
  }
  const std::string text = read_all(f);
  std::fclose(f);
  EXPECT_EQ(text.find('\r'), std::string::npos);
  std::size_t lines = 0;
  for (char c : text) lines += c == '\n';
  EXPECT_EQ(lines, 11u) << text;  // one at each tenth and the last one
  EXPECT_NE(text.find("qualm eval: 100/100  ok"), std::string::npos) << text;
}

TEST(Progress, OnATerminalRedrawsOneLineAndQuietWritesNothing) {
  std::FILE* f = std::tmpfile();
  ASSERT_NE(f, nullptr);
  {
    base::Progress p("qualm dataset", 10, {.stream = f, .terminal = 1});
    p.advance(10);
  }
  const std::string text = read_all(f);
  std::fclose(f);
  EXPECT_EQ(text.front(), '\r');
  EXPECT_EQ(text.back(), '\n');
  EXPECT_NE(text.find("[##############################] 10/10"), std::string::npos) << text;

  std::FILE* q = std::tmpfile();
  {
    base::Progress p("quiet", 10, {.quiet = true, .stream = q, .terminal = 1});
    p.advance(10);
  }
  EXPECT_EQ(read_all(q), "");
  std::fclose(q);
}

TEST(Parallel, VisitsEveryIndexOnce) {
  std::vector<std::atomic<int>> seen(1000);
  base::parallel_for(seen.size(), 4, [&](std::size_t i) { ++seen[i]; });
  for (const auto& s : seen) ASSERT_EQ(s.load(), 1);
  base::parallel_for(0, 2, [](std::size_t) { FAIL(); });
}

TEST(Parallel, RethrowsTheFirstExceptionAndStopsHandingOut) {
  std::atomic<int> ran{0};
  EXPECT_THROW(base::parallel_for(10000, 2,
                                  [&](std::size_t i) {
                                    ++ran;
                                    if (i == 3) throw std::runtime_error("episode 3");
                                    // Long enough that the other thread cannot finish
                                    // the 10000 while the throwing one is descheduled.
                                    std::this_thread::sleep_for(std::chrono::microseconds(200));
                                  }),
               std::runtime_error);
  EXPECT_LT(ran.load(), 10000);
}

// Runs `args` through base::parse on an app with one subcommand whose callback does `act`.
int exit_of(
    std::vector<std::string> args, std::function<void()> act = [] {}) {
  CLI::App app{"test"};
  int n = 0;
  app.add_option("--n", n)->check(CLI::Range(1, 3));
  app.set_version_flag("--version", "test 1");
  auto* sub = app.add_subcommand("go");
  sub->callback(act);
  args.insert(args.begin(), "test");
  std::vector<char*> argv;
  for (auto& a : args) argv.push_back(a.data());
  testing::internal::CaptureStdout();
  testing::internal::CaptureStderr();
  const auto code = base::parse(app, int(argv.size()), argv.data(), "test");
  testing::internal::GetCapturedStdout();
  const std::string err = testing::internal::GetCapturedStderr();
  if (!err.empty()) {
    EXPECT_EQ(err.rfind("test: ", 0), 0u) << err;  // the program's name first
  }
  return code.value_or(-1);
}

TEST(Cli, ExitStatusesFollowTheConvention) {
  EXPECT_EQ(exit_of({"go"}), -1);  // parsed: the program goes on
  EXPECT_EQ(exit_of({"--help"}), base::kExitOk);
  EXPECT_EQ(exit_of({"--version"}), base::kExitOk);
  EXPECT_EQ(exit_of({"--bogus"}), base::kExitUsage);
  EXPECT_EQ(exit_of({"--n", "7"}), base::kExitUsage);
  EXPECT_EQ(exit_of({"go"}, [] { throw base::UsageError("bad file"); }), base::kExitUsage);
  EXPECT_EQ(exit_of({"go"}, [] { throw std::runtime_error("disk full"); }), base::kExitRuntime);
  EXPECT_EQ(exit_of({"go"}, [] { throw base::ExitWith(base::kExitCheckFailed, "gate"); }),
            base::kExitCheckFailed);
}

TEST(Cli, LogLinesStartWithTheProgramsNameAndGoToStderr) {
  testing::internal::CaptureStdout();
  testing::internal::CaptureStderr();
  base::set_log_pattern("qualm-test", false);
  base::set_log_pattern("qualm-test", false);  // again: replaced, not an error
  spdlog::warn("disk {}% full", 91);
  spdlog::info("ready");
  spdlog::default_logger()->flush();
  EXPECT_EQ(testing::internal::GetCapturedStdout(), "");
  EXPECT_EQ(testing::internal::GetCapturedStderr(),
            "qualm-test: warning: disk 91% full\nqualm-test: ready\n");
}

TEST(Cli, UnknownValuesAreNamedWithTheKnownOnes) {
  try {
    base::require_known("robot", "robot-9", {"robot-1", "robot-2"}, "fleet.db");
    FAIL();
  } catch (const base::UsageError& e) {
    EXPECT_STREQ(e.what(), "no robot 'robot-9' in fleet.db; known: robot-1, robot-2");
  }
  EXPECT_NO_THROW(base::require_known("robot", "robot-2", {"robot-1", "robot-2"}, "fleet.db"));
}

}  // namespace
