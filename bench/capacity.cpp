// Capacity of one base station: how many real-time robots one qualm-storage records.
//
// Three measurements, in one run:
//
//  1. Isolation, in this process: PNG encoding of one camera frame exactly as the storage
//     service does it (rgb8 -> BGR, cv::imencode level 3, on frames the simulator
//     rendered); storage::EpisodeWriter committing a query's records (step, chunk with
//     K = 5 perturbed and sampled chunks, observation with or without its two PNG frames)
//     in a transaction per 100 ms as 1, 64 and 256 robots fill it; and DDS loopback: Observations
//     with two raw rgb8 frames from a writer to a recorder reader of a second participant (UDP, as
//     qualm.participant), flow-controlled.
//  2. Storage alone (`--storage-robots`): this process publishes what N robots at 20 Hz
//     control publish (a query every 4 steps: an Observation with both cameras, a
//     PolicyOutput, an Uncertainty; episode events every 75 queries) into one qualm-storage,
//     frames stored (`--frame-every 1`) and not (`--frame-every 1000000000`). Storage's CPU,
//     also by thread (main: take + PNG; the EpisodeWriter's: SQLite; Fast DDS's), how far
//     its database is behind (the newest stored observation against now), what it
//     received of what was sent, its drops, the host's UDP receive-buffer overflows, and
//     the database's growth.
//  3. The real fleet (`--robots`): N `qualm-robot --realtime` with a qualm-policy and a
//     qualm-uncertainty each (as on robot computers) and one qualm-storage, all on this
//     machine. CPU per process (utime + stime from /proc/<pid>/stat over the window, as
//     bench/fleet.cpp), queries per robot per second, the answer latency (observation sent
//     -> PolicyOutput published), the schedule lag (an observation's send against its tick:
//     episode start + step x 50 ms), storage's lag and drops, the database's growth.
//
// Database growth is logical: page_count x page_size of a read-only connection (WAL
// included) at the window's ends, and the frames table's pages from dbstat, so a WAL
// checkpoint inside the window does not distort it. Per robot-hour: growth / (N x window)
// x 3600.
//
//   bench_capacity [--robots 1,2,4,8] [--storage-robots 1,8,32,64] [--seconds 20]
//                  [--domain 218] [--frame-every 1] [--json PATH] [--skip-fleet]
//                  [--skip-storage] [--skip-isolation]
//
// Domains: --domain for the fleet, +1 for storage alone, +2 for DDS loopback (218-220 by
// default, used nowhere else; ids above 232 overflow RTPS's port mapping and every
// Participant refuses them). The temp databases (one directory under $TMPDIR) are removed
// at the end.
#include "bench/processes.hpp"
#include "services/common/dds.hpp"
#include "sim/episode.hpp"
#include "sim/scene.hpp"
#include "storage/writer.hpp"

#include <spdlog/spdlog.h>
#include <sqlite3.h>
#include <CLI/CLI.hpp>
#include <nlohmann/json.hpp>
#include <opencv2/core.hpp>
#include <opencv2/imgcodecs.hpp>
#include <opencv2/imgproc.hpp>

#include <fcntl.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/wait.h>
#include <unistd.h>

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <fstream>
#include <map>
#include <set>
#include <sstream>
#include <thread>

namespace {

namespace fs = std::filesystem;
namespace topics = qualm::topics;
using namespace std::chrono_literals;
using Clock = std::chrono::steady_clock;
using nlohmann::json;

constexpr int kStepsPerQuery = 4;          // qualm-robot's default --open-loop
constexpr double kQueriesPerSecond = 5.0;  // 20 Hz control / 4 actions per query
constexpr int kQueriesPerEpisode = 75;     // storage alone: 300-step episodes
constexpr double kControlPeriodMs = 50.0;  // 20 Hz

// ---- processes and their CPU (as bench/fleet.cpp) ------------------------------------

using qualm::bench::Child;
using qualm::bench::cpu_seconds;
using qualm::bench::loadavg;
using qualm::bench::rss_mib;
using qualm::bench::spawn;
using qualm::bench::stop;

// CPU seconds of each thread of a process, by thread id.
std::map<pid_t, double> thread_cpu(pid_t pid) {
  std::map<pid_t, double> out;
  std::error_code ec;
  for (const auto& e : fs::directory_iterator("/proc/" + std::to_string(pid) + "/task", ec)) {
    const pid_t tid = pid_t(std::stol(e.path().filename().string()));
    out[tid] = cpu_seconds(pid, tid);
  }
  return out;
}

// qualm-storage's CPU over a window by thread: its main thread runs the dispatcher (take,
// deserialize, validate, PNG-encode); the EpisodeWriter's thread (SQLite) is the last one
// started, after the participant's (so the highest id at the window's start); the rest
// are Fast DDS's (UDP receive, events) and the signal watcher.
struct StorageThreads {
  double main = 0, writer = 0, dds = 0;  // CPU seconds
};

StorageThreads storage_threads(pid_t pid, const std::map<pid_t, double>& before,
                               const std::map<pid_t, double>& after) {
  StorageThreads t;
  const pid_t writer = before.empty() ? -1 : before.rbegin()->first;
  for (const auto& [tid, cpu] : after) {
    const auto b = before.find(tid);
    const double d = cpu - (b == before.end() ? 0.0 : b->second);
    (tid == pid ? t.main : tid == writer ? t.writer : t.dds) += d;
  }
  return t;
}

json threads_json(const StorageThreads& t, double window) {
  return {{"main_core", t.main / window},
          {"writer_core", t.writer / window},
          {"dds_core", t.dds / window}};
}

double self_cpu_seconds() {
  rusage u{};
  getrusage(RUSAGE_SELF, &u);
  return double(u.ru_utime.tv_sec + u.ru_stime.tv_sec) +
         1e-6 * double(u.ru_utime.tv_usec + u.ru_stime.tv_usec);
}

// The host's UDP datagrams dropped for a full socket receive buffer (RcvbufErrors of
// /proc/net/snmp): every process's, so other users' show too.
double udp_rcvbuf_errors() {
  std::ifstream in("/proc/net/snmp");
  std::vector<std::string> names, values;
  for (std::string line; std::getline(in, line);) {
    if (line.rfind("Udp: ", 0) != 0) continue;
    std::istringstream words(line.substr(5));
    auto& into = names.empty() ? names : values;
    for (std::string w; words >> w;) into.push_back(w);
    if (!values.empty()) break;
  }
  for (std::size_t i = 0; i < names.size() && i < values.size(); ++i) {
    if (names[i] == "RcvbufErrors") return std::stod(values[i]);
  }
  return 0;
}

std::string cpu_model() {
  std::ifstream in("/proc/cpuinfo");
  for (std::string line; std::getline(in, line);) {
    if (line.rfind("model name", 0) == 0) return line.substr(line.find(':') + 2);
  }
  return "unknown";
}

double percentile(std::vector<double> v, double q) {
  if (v.empty()) return 0;
  std::sort(v.begin(), v.end());
  return v[std::size_t(q * double(v.size() - 1) + 0.5)];
}

double seconds_since(Clock::time_point t) {
  return std::chrono::duration<double>(Clock::now() - t).count();
}

qualm::dds::ParticipantOptions participant_options(int domain, const std::string& name) {
  qualm::dds::ParticipantOptions o;
  o.domain_id = domain;
  o.name = name;
  return o;
}

// ---- the database, read from outside ----------------------------------------------

struct Db {
  sqlite3* db = nullptr;
  explicit Db(const fs::path& path) {
    if (sqlite3_open_v2(path.c_str(), &db, SQLITE_OPEN_READONLY, nullptr) != SQLITE_OK) {
      sqlite3_close(db);
      db = nullptr;
    }
    if (db) sqlite3_busy_timeout(db, 2000);
  }
  ~Db() { sqlite3_close(db); }
  Db(const Db&) = delete;
  Db& operator=(const Db&) = delete;
  // Rows of a query, each column as a double (NULL -> 0) or text.
  template <typename F>
  void each(const std::string& sql, F&& row) {
    sqlite3_stmt* st = nullptr;
    if (!db || sqlite3_prepare_v2(db, sql.c_str(), -1, &st, nullptr) != SQLITE_OK) return;
    while (sqlite3_step(st) == SQLITE_ROW) row(st);
    sqlite3_finalize(st);
  }
  double scalar(const std::string& sql) {
    double v = 0;
    each(sql, [&](sqlite3_stmt* st) { v = sqlite3_column_double(st, 0); });
    return v;
  }
};

struct DbSize {
  double total = 0;   // page_count x page_size, bytes (the WAL's committed pages included)
  double frames = 0;  // pages of the frames table and its key index
};

DbSize db_size(const fs::path& path) {
  DbSize s;
  if (!fs::exists(path)) return s;
  Db db(path);
  s.total = db.scalar("PRAGMA page_count") * db.scalar("PRAGMA page_size");
  s.frames = db.scalar(
      "SELECT coalesce(sum(pgsize), 0) FROM dbstat WHERE name = 'frames' OR name LIKE "
      "'sqlite_autoindex_frames%'");
  return s;
}

double file_bytes(const fs::path& path) {
  double b = 0;
  for (const auto* suffix : {"", "-wal"}) {
    std::error_code ec;
    const auto n = fs::file_size(path.string() + suffix, ec);
    if (!ec) b += double(n);
  }
  return b;
}

// How far storage is behind: now - the newest stored observation's stamp, seconds.
double storage_lag_s(const fs::path& path) {
  Db db(path);
  const double newest = db.scalar("SELECT max(stamp_ns) FROM observations");
  if (newest <= 0) return -1;
  return (double(qualm::dds::now_ns()) - newest) * 1e-9;
}

// Drops and the last received count in storage's ServiceStatus.
struct StorageStatus {
  std::uint64_t received = 0, dropped = 0;
};

void read_status(qualm::dds::Reader<topics::ServiceStatus>& reader, StorageStatus& s) {
  for (const auto& st : reader.take()) {
    if (st.service_id() != "storage") continue;
    s.received = st.received();
    s.dropped = 0;
    for (const auto& d : st.dropped()) s.dropped += d.count();
  }
}

// ---- what a robot sends, made here --------------------------------------------------

struct Frames {
  std::vector<std::vector<std::uint8_t>> agentview, wrist;  // rgb8 [side, side, 3]
  int side = 0;
};

// Frames the simulator rendered along an episode with a moving arm, as qualm-robot sends.
Frames render_frames(int side, int count) {
  qualm::sim::SceneLibrary library(qualm::sim::default_scene_directory());
  qualm::sim::Episode ep(library, "goal", 0, 3'000'000, {side, side});
  Frames f;
  f.side = side;
  for (int i = 0; i < count && !ep.done(); ++i) {
    const auto& obs = ep.observation();
    f.agentview.push_back(obs.agentview.pixels);
    f.wrist.push_back(obs.wrist.pixels);
    for (int a = 0; a < kStepsPerQuery && !ep.done(); ++a) {
      qualm::sim::Action action{};
      action[0] = float(0.6 * std::sin(0.2 * i));
      action[1] = float(0.6 * std::cos(0.15 * i));
      action[2] = float(-0.3);
      ep.step(action);
    }
  }
  return f;
}

// As services/storage/storage_service.cpp encodes a frame.
bool encode_png(const std::vector<std::uint8_t>& rgb8, int side, std::vector<std::uint8_t>& png) {
  cv::Mat rgb(side, side, CV_8UC3, const_cast<std::uint8_t*>(rgb8.data()));
  cv::Mat bgr;
  cv::cvtColor(rgb, bgr, cv::COLOR_RGB2BGR);
  return cv::imencode(".png", bgr, png, {cv::IMWRITE_PNG_COMPRESSION, 3});
}

topics::Image image(const std::string& camera, const std::vector<std::uint8_t>& px, int side) {
  topics::Image img;
  img.camera(camera);
  img.width(std::uint16_t(side));
  img.height(std::uint16_t(side));
  img.encoding("rgb8");
  img.data(px);
  return img;
}

topics::Observation make_observation(const std::string& robot, const std::string& episode, int step,
                                     const Frames& f, std::size_t frame) {
  topics::Observation o;
  o.robot_id(robot);
  o.version(topics::TOPIC_VERSION);
  o.episode_id(episode);
  o.step(std::uint32_t(step));
  o.stamp_ns(qualm::dds::now_ns());
  o.suite("goal");
  o.task(0);
  o.instruction("put the bowl on the plate");
  o.proprio(std::vector<float>(8, 0.1f));
  o.images({image("agentview", f.agentview[frame % f.agentview.size()], f.side),
            image("wrist", f.wrist[frame % f.wrist.size()], f.side)});
  return o;
}

// flow-kp3's output: H = 8, d = 7, K = 5 perturbed and 5 sampled chunks.
topics::PolicyOutput make_output(const std::string& robot, const std::string& episode, int step) {
  topics::PolicyOutput p;
  p.robot_id(robot);
  p.version(topics::TOPIC_VERSION);
  p.episode_id(episode);
  p.step(std::uint32_t(step));
  p.stamp_ns(qualm::dds::now_ns());
  p.model_id("flow-kp3");
  p.head("flow");
  p.horizon(8);
  p.action_dim(7);
  p.samples(5);
  p.sigma(0.25f);
  std::vector<float> nominal(56), k(280);
  for (std::size_t i = 0; i < k.size(); ++i) k[i] = float(std::sin(0.37 * double(i + step)));
  for (std::size_t i = 0; i < nominal.size(); ++i) nominal[i] = k[i] * 0.5f;
  p.nominal(nominal);
  p.perturbed(k);
  p.sampled(k);
  p.inference_ms(19.0);
  p.build_isa("native");
  p.cpu_model("bench");
  p.model_threads(1);
  return p;
}

topics::Uncertainty make_uncertainty(const std::string& robot, const std::string& episode, int step,
                                     int query) {
  topics::Uncertainty u;
  u.robot_id(robot);
  u.version(topics::TOPIC_VERSION);
  u.episode_id(episode);
  u.step(std::uint32_t(step));
  u.stamp_ns(qualm::dds::now_ns());
  u.query(std::uint32_t(query));
  const auto score = [&](bool valid) {
    topics::MethodScore m;
    m.valid(valid);
    m.chunk(0.01 * query);
    m.window(0.01 * query);
    m.running_max(0.01 * query);
    m.threshold(0.5);
    m.alert(false);
    return m;
  };
  u.perturbation(score(true));
  u.sampling(score(true));
  u.consistency(score(query > 0));
  u.fused(score(false));
  return u;
}

topics::EpisodeEvent make_event(const std::string& robot, const std::string& episode,
                                topics::EpisodePhase phase, int length) {
  topics::EpisodeEvent e;
  e.robot_id(robot);
  e.version(topics::TOPIC_VERSION);
  e.episode_id(episode);
  e.step(phase == topics::EPISODE_START ? 0 : std::uint32_t(length));
  e.stamp_ns(qualm::dds::now_ns());
  e.phase(phase);
  e.suite("goal");
  e.task(0);
  e.seed(1);
  e.instruction("put the bowl on the plate");
  e.max_steps(kQueriesPerEpisode * kStepsPerQuery);
  e.model_id("flow-kp3");
  e.outcome(phase == topics::EPISODE_START ? topics::OUTCOME_NONE : topics::OUTCOME_SUCCESS);
  e.length(std::uint32_t(length));
  return e;
}

// ---- 1. isolation -------------------------------------------------------------------

json measure_png(const Frames& f) {
  std::vector<std::uint8_t> png;
  double bytes = 0;
  int n = 0;
  const double cpu0 = self_cpu_seconds();
  const auto t0 = Clock::now();
  while (seconds_since(t0) < 1.5) {
    const auto& px = (n % 2 ? f.wrist : f.agentview)[std::size_t(n / 2) % f.agentview.size()];
    encode_png(px, f.side, png);
    bytes += double(png.size());
    ++n;
  }
  const double wall = seconds_since(t0), cpu = self_cpu_seconds() - cpu0;
  return {{"frames", n},
          {"side", f.side},
          {"ms_per_frame_wall", 1e3 * wall / n},
          {"ms_per_frame_cpu", 1e3 * cpu / n},
          {"png_bytes_mean", bytes / n},
          {"raw_bytes", f.side * f.side * 3}};
}

// The records of one query of one robot (step, chunk, observation [+ 2 frames]), with the
// episode's start before its first query and its end after its last.
void add_query(std::vector<qualm::storage::Record>& out, const std::string& robot, int episode,
               int query, const std::vector<std::vector<std::uint8_t>>* pngs, std::size_t frame,
               int side) {
  const std::string id = robot + "-writer-" + std::to_string(episode);
  const int step = kStepsPerQuery * query;
  if (query == 0) {
    out.push_back(qualm::storage::EpisodeStartRecord{
        id, robot, "goal", "", 0, 1, "put the bowl on the plate",
        kQueriesPerEpisode * kStepsPerQuery, "flow-kp3", qualm::dds::now_ns()});
  }
  qualm::storage::StepRecord st;
  st.episode_id = id;
  st.robot_id = robot;
  st.step = step;
  st.query = query;
  st.perturbation = st.sampling = {true, 0.01 * query, 0.01 * query, 0.01 * query, 0.5, false};
  st.consistency = {query > 0, 0.02, 0.02, 0.02, 0.5, false};
  out.push_back(st);
  static const auto chunk = make_output(robot, "", 0);
  qualm::storage::ChunkRecord c;
  c.episode_id = id;
  c.robot_id = robot;
  c.step = step;
  c.model_id = "flow-kp3";
  c.head = "flow";
  c.horizon = 8;
  c.action_dim = 7;
  c.samples = 5;
  c.sigma = 0.25;
  c.inference_ms = 19;
  c.nominal = chunk.nominal();
  c.perturbed = chunk.perturbed();
  c.sampled = chunk.sampled();
  c.build_isa = "native";
  c.cpu_model = "bench";
  c.model_threads = 1;
  out.push_back(c);
  qualm::storage::ObservationRecord o;
  o.episode_id = id;
  o.robot_id = robot;
  o.step = step;
  o.proprio.assign(8, 0.1f);
  if (pngs) {
    const std::size_t k = 2 * (frame % (pngs->size() / 2));
    o.frames.push_back({"agentview", side, side, (*pngs)[k]});
    o.frames.push_back({"wrist", side, side, (*pngs)[k + 1]});
  }
  out.push_back(o);
  if (query == kQueriesPerEpisode - 1) {
    out.push_back(qualm::storage::EpisodeEndRecord{id, robot, "success", step + kStepsPerQuery, "",
                                                   qualm::dds::now_ns()});
  }
}

// EpisodeWriter as the storage service drives it at `robots` robots: a transaction per
// 100 ms (its --batch-ms) holding what arrived in it, half the robots' queries (one every
// 200 ms each), each transaction recomputing the summaries of the episodes it touches.
// The robots' episodes are at spread-out points (prefilled, not timed), as in a fleet.
json measure_writer(const fs::path& dir, const Frames& f, bool frames, int robots, int queries) {
  std::vector<std::vector<std::uint8_t>> pngs;
  for (std::size_t i = 0; i < f.agentview.size(); ++i) {
    for (const auto* cam : {&f.agentview, &f.wrist}) {
      pngs.emplace_back();
      encode_png((*cam)[i], f.side, pngs.back());
    }
  }
  const fs::path path =
      dir / ("writer-" + std::to_string(robots) + (frames ? "-frames" : "") + ".db");
  auto writer = qualm::storage::EpisodeWriter::open(path.string());
  if (!writer.ok()) return {{"error", writer.status().message()}};
  struct Robot {
    std::string id;
    int episode = 0, query = 0;
  };
  std::vector<Robot> fleet;
  std::vector<qualm::storage::Record> batch;
  std::size_t frame = 0;
  const auto next_query = [&](Robot& r) {
    add_query(batch, r.id, r.episode, r.query, frames ? &pngs : nullptr, frame++, f.side);
    if (++r.query == kQueriesPerEpisode) {
      r.query = 0;
      ++r.episode;
    }
  };
  for (int r = 0; r < robots; ++r) {
    fleet.push_back({"robot-" + std::to_string(r + 1), 0, 0});
    for (int q = 0; q < (r * kQueriesPerEpisode) / robots; ++q) next_query(fleet.back());
  }
  for (auto& rec : batch) writer.value()->put(std::move(rec));
  batch.clear();
  auto status = writer.value()->flush();
  const double bytes0 = db_size(path).total;
  const double cpu0 = self_cpu_seconds();
  const auto t0 = Clock::now();
  int done = 0, transactions = 0;
  for (int slice = 0; done < queries; ++slice) {
    for (int r = slice % 2; r < robots && done < queries; r += 2, ++done) {
      next_query(fleet[std::size_t(r)]);
    }
    if (batch.empty()) continue;
    for (auto& rec : batch) writer.value()->put(std::move(rec));
    batch.clear();
    if (auto st = writer.value()->flush(); !st.ok() && status.ok()) status = st;
    ++transactions;
  }
  const double wall = seconds_since(t0), cpu = self_cpu_seconds() - cpu0;
  const double bytes = db_size(path).total - bytes0;
  writer.value().reset();
  fs::remove(path);
  const double ms_per_query = 1e3 * cpu / queries;
  return {{"frames", frames},
          {"robots", robots},
          {"queries", queries},
          {"transactions", transactions},
          {"ok", status.ok()},
          {"queries_per_s", queries / wall},
          {"ms_per_query_cpu", ms_per_query},
          {"robots_per_core", 1e3 / (ms_per_query * kQueriesPerSecond)},
          {"bytes_per_query", bytes / queries}};
}

// Observations with two raw frames, writer -> recorder reader of another participant,
// at most `window` samples in flight (a reliable keep-last writer does not wait).
json measure_dds(int domain, const Frames& f, int samples) {
  qualm::dds::Participant tx(participant_options(domain, "bench-capacity-tx"));
  qualm::dds::Participant rx(participant_options(domain, "bench-capacity-rx"));
  auto writer = tx.make_writer<topics::Observation>();
  auto reader = rx.make_reader<topics::Observation>(
      qualm::dds::TopicTraits<topics::Observation>::name, "qualm.stream.recorder");
  const auto wait_match = Clock::now();
  while ((writer.matched_readers() == 0 || reader.matched_writers() == 0) &&
         seconds_since(wait_match) < 10) {
    std::this_thread::sleep_for(20ms);
  }
  std::vector<topics::Observation> ready;
  for (int i = 0; i < 64; ++i) {
    ready.push_back(make_observation("robot-" + std::to_string(i % 8 + 1),
                                     "dds-" + std::to_string(i % 8), i, f, std::size_t(i)));
  }
  int sent = 0, received = 0;
  constexpr int window = 128;
  const double cpu0 = self_cpu_seconds();
  const auto t0 = Clock::now();
  auto last_progress = Clock::now();
  while (received < samples && Clock::now() - last_progress < 3s) {
    while (sent < samples && sent - received < window) {
      auto& o = ready[std::size_t(sent) % ready.size()];
      o.step(std::uint32_t(sent));
      writer.write(o);
      ++sent;
    }
    reader.raw()->wait_for_unread_message(eprosima::fastrtps::Duration_t(0, 10000000));
    const auto got = reader.take().size();
    if (got) last_progress = Clock::now();
    received += int(got);
  }
  const double wall = seconds_since(t0), cpu = self_cpu_seconds() - cpu0;
  return {{"sent", sent},
          {"received", received},
          {"bytes_per_sample", 2 * f.side * f.side * 3},
          {"samples_per_s", received / wall},
          {"ms_per_sample_cpu", received ? 1e3 * cpu / received : 0.0}};
}

// ---- 2. storage alone ---------------------------------------------------------------

struct Growth {
  double total_per_robot_hour = 0, without_frames_per_robot_hour = 0;
};

Growth growth(const DbSize& a, const DbSize& b, int robots, double seconds) {
  const double per = 3600.0 / (double(robots) * seconds);
  return {(b.total - a.total) * per, ((b.total - b.frames) - (a.total - a.frames)) * per};
}

json run_storage_alone(int robots, bool frames, double seconds, int domain, const fs::path& bin,
                       const fs::path& dir, const Frames& f) {
  const fs::path db = dir / ("alone-" + std::to_string(robots) + (frames ? "-frames" : "") + ".db");
  qualm::dds::Participant participant(participant_options(domain, "bench-capacity"));
  auto events = participant.make_writer<topics::EpisodeEvent>();
  auto observations = participant.make_writer<topics::Observation>();
  auto outputs = participant.make_writer<topics::PolicyOutput>();
  auto scores = participant.make_writer<topics::Uncertainty>();
  auto statuses = participant.make_reader<topics::ServiceStatus>();
  std::vector<Child> storage = {
      {"storage",
       spawn({(bin / "services/storage/qualm-storage").string(), "--domain", std::to_string(domain),
              "--db", db.string(), "--frame-every", frames ? "1" : "1000000000", "--status-period",
              "1", "--log-level", "warn"})}};
  const auto t_match = Clock::now();
  while ((observations.matched_readers() == 0 || scores.matched_readers() == 0 ||
          events.matched_readers() == 0 || outputs.matched_readers() == 0) &&
         seconds_since(t_match) < 20) {
    std::this_thread::sleep_for(20ms);
  }
  struct Robot {
    std::string id, episode;
    int episodes = 0, query = 0;
    Clock::time_point due;
  };
  std::vector<Robot> fleet(static_cast<std::size_t>(robots));
  const auto start = Clock::now();
  const auto period = std::chrono::duration_cast<Clock::duration>(
      std::chrono::duration<double>(1.0 / kQueriesPerSecond));
  for (int r = 0; r < robots; ++r) {
    fleet[std::size_t(r)].id = "robot-" + std::to_string(r + 1);
    fleet[std::size_t(r)].due = start + period * r / robots;  // spread over the period
  }
  std::uint64_t frame = 0, published = 0;
  StorageStatus status;
  const auto publish_until = [&](Clock::time_point end) {
    while (Clock::now() < end) {
      auto next = std::min_element(fleet.begin(), fleet.end(),
                                   [](const Robot& a, const Robot& b) { return a.due < b.due; });
      if (next->due > Clock::now()) std::this_thread::sleep_until(std::min(next->due, end));
      if (Clock::now() < next->due) continue;
      Robot& r = *next;
      if (r.query == 0) {
        r.episode = r.id + "-alone-" + std::to_string(r.episodes++);
        events.write(make_event(r.id, r.episode, topics::EPISODE_START, 0));
        ++published;
      }
      const int step = kStepsPerQuery * r.query;
      observations.write(make_observation(r.id, r.episode, step, f, frame++));
      outputs.write(make_output(r.id, r.episode, step));
      scores.write(make_uncertainty(r.id, r.episode, step, r.query));
      published += 3;
      if (++r.query == kQueriesPerEpisode) {
        events.write(make_event(r.id, r.episode, topics::EPISODE_END, step + kStepsPerQuery));
        ++published;
        r.query = 0;
      }
      r.due += period;
      read_status(statuses, status);
    }
  };
  publish_until(Clock::now() + 3s);  // warm-up: the first transactions, the caches
  const DbSize size0 = db_size(db);
  const double storage0 = cpu_seconds(storage[0].pid), self0 = self_cpu_seconds();
  const auto threads0 = thread_cpu(storage[0].pid);
  const double udp0 = udp_rcvbuf_errors();
  const auto published0 = published;
  const auto t0 = Clock::now();
  publish_until(
      t0 + std::chrono::duration_cast<Clock::duration>(std::chrono::duration<double>(seconds)));
  const double window = seconds_since(t0);
  const double storage_cpu = cpu_seconds(storage[0].pid) - storage0;
  const auto threads = storage_threads(storage[0].pid, threads0, thread_cpu(storage[0].pid));
  const double udp_drops = udp_rcvbuf_errors() - udp0;
  const double self_cpu = self_cpu_seconds() - self0;
  const double lag = storage_lag_s(db);
  const DbSize size1 = db_size(db);
  const double rss = rss_mib(storage[0].pid);
  std::this_thread::sleep_for(1200ms);  // one more status
  read_status(statuses, status);
  stop(storage, 30s);
  const auto g = growth(size0, size1, robots, window);
  const double cores = storage_cpu / window;
  return {{"robots", robots},
          {"frames", frames},
          {"window_s", window},
          {"samples_per_s", double(published - published0) / window},
          {"storage_cpu_core", cores},
          {"storage_threads", threads_json(threads, window)},
          {"storage_cpu_pct_per_robot", 100.0 * cores / robots},
          {"publisher_cpu_core", self_cpu / window},
          {"storage_rss_mib", rss},
          {"storage_lag_s", lag},
          {"storage_dropped", status.dropped},
          {"published_total", published},
          {"udp_rcvbuf_errors", udp_drops},
          {"storage_received_total", status.received},
          {"db_bytes_per_robot_hour", g.total_per_robot_hour},
          {"db_bytes_per_robot_hour_without_frames", g.without_frames_per_robot_hour},
          {"file_plus_wal_bytes", file_bytes(db)}};
}

// ---- 3. the real fleet --------------------------------------------------------------

json run_fleet(int robots, double seconds, int domain, const fs::path& bin, const fs::path& dir,
               const std::string& model, int frame_every) {
  const std::string d = std::to_string(domain);
  const auto service = [&](const std::string& name) {
    return (bin / "services" / name / ("qualm-" + name)).string();
  };
  const fs::path db = dir / ("fleet-" + std::to_string(robots) + ".db");
  qualm::dds::Participant participant(participant_options(domain, "bench-capacity"));
  auto scores = participant.make_reader<topics::Uncertainty>();
  auto outputs = participant.make_reader<topics::PolicyOutput>();
  auto events = participant.make_reader<topics::EpisodeEvent>();
  auto statuses = participant.make_reader<topics::ServiceStatus>();

  std::vector<Child> workers, fleet;
  workers.push_back({"storage", spawn({service("storage"), "--domain", d, "--db", db.string(),
                                       "--frame-every", std::to_string(frame_every),
                                       "--status-period", "1", "--log-level", "warn"})});
  for (int r = 1; r <= robots; ++r) {
    const std::string id = "robot-" + std::to_string(r);
    workers.push_back(
        {"uncertainty", spawn({service("uncertainty"), "--domain", d, "--robots", id,
                               "--service-id", "uncertainty/" + id, "--log-level", "warn"})});
    workers.push_back({"policy", spawn({service("policy"), "--domain", d, "--model", model,
                                        "--robots", id, "--service-id", "policy/" + id, "--K", "5",
                                        "--sigma", "0.25", "--log-level", "warn"})});
  }
  for (int r = 1; r <= robots; ++r) {
    fleet.push_back({"robot", spawn({service("robot"), "--domain", d, "--robot-id",
                                     "robot-" + std::to_string(r), "--suites",
                                     "goal,goal-env,goal-pos", "--episodes", "7", "--first-seed",
                                     std::to_string(3'000'000 + 1000 * r), "--loop", "--realtime",
                                     "--wait-services", "120", "--log-level", "warn"})});
  }
  int aborted = 0, ended = 0;
  std::string abort_reason;
  const auto count_events = [&] {
    for (const auto& e : events.take()) {
      if (e.phase() != topics::EPISODE_END) continue;
      ++ended;
      if (e.outcome() == topics::OUTCOME_ABORTED) {
        ++aborted;
        if (abort_reason.empty()) abort_reason = e.reason();
      }
    }
  };
  StorageStatus status;
  std::set<std::string> seen;
  const auto warm = Clock::now();
  while (int(seen.size()) < robots && seconds_since(warm) < 150) {
    for (const auto& u : scores.take()) seen.insert(u.robot_id());
    outputs.take();
    count_events();
    read_status(statuses, status);
    std::this_thread::sleep_for(20ms);
  }
  json row = {{"robots", robots}};
  if (int(seen.size()) < robots) {
    std::fprintf(stderr, "bench_capacity: only %zu of %d robots answered within 150 s\n",
                 seen.size(), robots);
    row["error"] = "not every robot answered";
    stop(fleet, 10s);
    stop(workers, 30s);
    return row;
  }
  std::this_thread::sleep_for(2s);
  scores.take();
  outputs.take();
  count_events();
  const int aborted_before = aborted, ended_before = ended;
  const double self0 = self_cpu_seconds();
  const DbSize size0 = db_size(db);
  std::map<pid_t, double> before;
  for (auto* group : {&workers, &fleet})
    for (const auto& c : *group) before[c.pid] = cpu_seconds(c.pid);
  const auto threads0 = thread_cpu(workers[0].pid);
  const double udp0 = udp_rcvbuf_errors();
  const std::uint64_t t0_ns = qualm::dds::now_ns();
  const auto t0 = Clock::now();
  std::map<std::pair<std::string, std::uint32_t>, std::uint64_t> answered;  // -> output stamp
  std::uint64_t queries = 0;
  const auto poll = [&] {
    queries += scores.take().size();
    for (const auto& o : outputs.take()) answered[{o.episode_id(), o.step()}] = o.stamp_ns();
    count_events();
    read_status(statuses, status);
  };
  while (seconds_since(t0) < seconds) {
    poll();
    std::this_thread::sleep_for(10ms);
  }
  poll();
  const double window = seconds_since(t0);
  const double self_cpu = self_cpu_seconds() - self0;
  const std::uint64_t t1_ns = qualm::dds::now_ns();
  const auto threads = storage_threads(workers[0].pid, threads0, thread_cpu(workers[0].pid));
  const double udp_drops = udp_rcvbuf_errors() - udp0;
  std::map<std::string, double> cpu;
  std::map<std::string, double> rss;
  for (auto* group : {&workers, &fleet}) {
    for (const auto& c : *group) {
      cpu[c.role] += cpu_seconds(c.pid) - before[c.pid];
      rss[c.role] = std::max(rss[c.role], rss_mib(c.pid));
    }
  }
  const double lag = storage_lag_s(db);
  const DbSize size1 = db_size(db);
  stop(fleet, 10s);
  std::this_thread::sleep_for(1200ms);
  read_status(statuses, status);
  stop(workers, 30s);

  // After storage flushed and closed: the window's observations with their answers.
  std::vector<double> latency, sched_lag;
  double stored_queries = 0, missing = 0;
  {
    Db reader(db);
    reader.each(
        "SELECT o.episode_id, o.step, o.stamp_ns, e.started_ns FROM observations o JOIN "
        "episodes e USING (episode_id) WHERE o.stamp_ns BETWEEN " +
            std::to_string(t0_ns) + " AND " + std::to_string(t1_ns),
        [&](sqlite3_stmt* st) {
          const std::string episode = reinterpret_cast<const char*>(sqlite3_column_text(st, 0));
          const auto step = std::uint32_t(sqlite3_column_int64(st, 1));
          const auto stamp = std::uint64_t(sqlite3_column_int64(st, 2));
          const auto started = std::uint64_t(sqlite3_column_int64(st, 3));
          ++stored_queries;
          sched_lag.push_back(1e-6 * (double(stamp) - double(started)) - kControlPeriodMs * step);
          if (auto it = answered.find({episode, step}); it != answered.end()) {
            latency.push_back(1e-6 * (double(it->second) - double(stamp)));
          }
        });
    missing = reader.scalar("SELECT coalesce(sum(value), 0) FROM ingest_counters");
  }
  const auto share_over = [](const std::vector<double>& v, double limit) {
    if (v.empty()) return 0.0;
    return double(std::count_if(v.begin(), v.end(), [&](double x) { return x > limit; })) /
           double(v.size());
  };
  const auto g = growth(size0, size1, robots, window);
  const auto pct_per_robot = [&](const std::string& role) {
    return 100.0 * cpu[role] / window / robots;
  };
  row.update({{"window_s", window},
              {"queries_per_robot_s", double(queries) / window / robots},
              {"latency_p50_ms", percentile(latency, 0.5)},
              {"latency_p95_ms", percentile(latency, 0.95)},
              {"answers_over_50ms", share_over(latency, kControlPeriodMs)},
              {"schedule_lag_p95_ms", percentile(sched_lag, 0.95)},
              {"schedule_lag_max_ms", percentile(sched_lag, 1.0)},
              {"queries_over_50ms_behind", share_over(sched_lag, kControlPeriodMs)},
              {"episodes_aborted", aborted - aborted_before},
              {"episodes_ended", ended - ended_before},
              {"abort_reason", abort_reason},
              {"cpu_pct_per_robot",
               {{"robot", pct_per_robot("robot")},
                {"policy", pct_per_robot("policy")},
                {"uncertainty", pct_per_robot("uncertainty")},
                {"storage", pct_per_robot("storage")}}},
              {"cpu_cores_total",
               (cpu["robot"] + cpu["policy"] + cpu["uncertainty"] + cpu["storage"]) / window},
              {"bench_cpu_core", self_cpu / window},
              {"storage_threads", threads_json(threads, window)},
              {"udp_rcvbuf_errors", udp_drops},
              {"storage_rss_mib", rss["storage"]},
              {"storage_lag_s", lag},
              {"storage_dropped", status.dropped},
              {"stored_queries_in_window", stored_queries},
              {"missing_chunks_observations", missing},
              {"db_bytes_per_robot_hour", g.total_per_robot_hour},
              {"db_bytes_per_robot_hour_without_frames", g.without_frames_per_robot_hour},
              {"loadavg", loadavg()}});
  return row;
}

double mib(double bytes) { return bytes / (1024.0 * 1024.0); }

// Removes the temp databases however the run ends (an exception included).
struct RemoveOnExit {
  fs::path dir;
  ~RemoveOnExit() {
    std::error_code ec;
    fs::remove_all(dir, ec);
  }
};

int run(int argc, char** argv) {
  CLI::App app{
      "Capacity of one base station: storage CPU, database growth and saturation for "
      "real-time robots with camera frames; PNG, SQLite and DDS measured alone"};
  std::vector<int> robot_counts = {1, 2, 4, 8};
  std::vector<int> storage_counts = {1, 8, 32, 64};
  double seconds = 20;
  int domain = 218, frame_every = 1, image_size = 64;
  std::string json_path;
  std::string model = (fs::canonical("/proc/self/exe").parent_path().parent_path().parent_path() /
                       "models/flow-kp3.qvla")
                          .string();
  bool skip_fleet = false, skip_storage = false, skip_isolation = false;
  app.add_option("--robots", robot_counts, "real-time fleet sizes (robot, policy, uncertainty)")
      ->delimiter(',');
  app.add_option("--storage-robots", storage_counts,
                 "robots simulated by this process for qualm-storage alone")
      ->delimiter(',');
  app.add_option("--seconds", seconds, "measured window per size")->capture_default_str();
  app.add_option("--domain", domain, "DDS domain of the fleet; +1 storage alone, +2 DDS loopback")
      ->capture_default_str()
      ->check(CLI::Range(0, 230));
  app.add_option("--frame-every", frame_every, "the fleet's qualm-storage --frame-every")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--image-size", image_size, "camera side for the isolation and storage alone")
      ->capture_default_str();
  app.add_option("--model", model, "weights file of the fleet's policies")->capture_default_str();
  app.add_option("--json", json_path, "also write every figure as JSON to this file");
  app.add_flag("--skip-fleet", skip_fleet, "no real fleet");
  app.add_flag("--skip-storage", skip_storage, "no storage-alone runs");
  app.add_flag("--skip-isolation", skip_isolation, "no PNG / SQLite / DDS measurements alone");
  CLI11_PARSE(app, argc, argv);
  spdlog::set_level(spdlog::level::warn);
  const fs::path bin = fs::canonical("/proc/self/exe").parent_path().parent_path();
  const fs::path dir =
      fs::temp_directory_path() / ("qualm-bench-capacity-" + std::to_string(::getpid()));
  fs::remove_all(dir);
  fs::create_directories(dir);
  const RemoveOnExit cleanup{dir};

  json out = {{"cpu_model", cpu_model()},
              {"cores", std::thread::hardware_concurrency()},
              {"loadavg_start", loadavg()},
              {"seconds", seconds},
              {"domain", domain}};
  std::printf("CPU: %s, %u cores; load average at start: %s\n", cpu_model().c_str(),
              std::thread::hardware_concurrency(), loadavg().c_str());
  const Frames frames = render_frames(image_size, 40);

  if (!skip_isolation) {
    const auto png = measure_png(frames);
    json writers = json::array();
    for (const int n : {1, 64, 256}) {
      for (const bool with_frames : {true, false}) {
        writers.push_back(measure_writer(dir, frames, with_frames, n, 3000));
      }
    }
    const auto dds = measure_dds(domain + 2, frames, 4000);
    out["isolation"] = {{"png", png}, {"writer", writers}, {"dds", dds}};
    std::printf("\nAlone (load %s):\n", loadavg().c_str());
    std::printf("  PNG encode %dx%d rgb8: %.3f ms CPU per frame, %.0f bytes (raw %d)\n", image_size,
                image_size, png["ms_per_frame_cpu"].get<double>(),
                png["png_bytes_mean"].get<double>(), png["raw_bytes"].get<int>());
    for (const auto& w : writers) {
      std::printf(
          "  EpisodeWriter, %3d robots, a transaction per 100 ms, step + chunk + observation%s: "
          "%.0f queries/s, %.3f ms CPU per query (%.0f robots per core), %.0f bytes per query\n",
          w["robots"].get<int>(), w["frames"].get<bool>() ? " + 2 frames" : "",
          w["queries_per_s"].get<double>(), w["ms_per_query_cpu"].get<double>(),
          w["robots_per_core"].get<double>(), w["bytes_per_query"].get<double>());
    }
    std::printf(
        "  DDS loopback, Observation with 2 raw frames (%d B): %.0f samples/s, %.3f ms CPU per "
        "sample (send + receive), %d of %d received\n",
        dds["bytes_per_sample"].get<int>(), dds["samples_per_s"].get<double>(),
        dds["ms_per_sample_cpu"].get<double>(), dds["received"].get<int>(), dds["sent"].get<int>());
    std::fflush(stdout);
  }

  if (!skip_storage) {
    std::printf(
        "\nqualm-storage alone, %.0f queries/s per robot (20 Hz control), %.0f s windows:\n",
        kQueriesPerSecond, seconds);
    std::printf("%6s %6s %9s %10s %19s %9s %10s %8s %9s %8s %9s %12s %10s %6s\n", "robots",
                "frames", "samples/s", "storage %", "main/writer/dds %", "%/robot", "publisher",
                "lag s", "recv/sent", "dropped", "UDP drops", "MiB/robot-h", "no-frames", "load");
    out["storage_alone"] = json::array();
    for (const int n : storage_counts) {
      for (const bool with_frames : {true, false}) {
        auto r = run_storage_alone(n, with_frames, seconds, domain + 1, bin, dir, frames);
        std::printf(
            "%6d %6s %9.0f %9.1f%% %5.1f / %4.1f / %4.1f %8.2f%% %9.1f%% %8.2f %9.4f %8llu %9.0f "
            "%12.1f %10.1f %s\n",
            n, with_frames ? "yes" : "no", r["samples_per_s"].get<double>(),
            100 * r["storage_cpu_core"].get<double>(),
            100 * r["storage_threads"]["main_core"].get<double>(),
            100 * r["storage_threads"]["writer_core"].get<double>(),
            100 * r["storage_threads"]["dds_core"].get<double>(),
            r["storage_cpu_pct_per_robot"].get<double>(),
            100 * r["publisher_cpu_core"].get<double>(), r["storage_lag_s"].get<double>(),
            double(r["storage_received_total"].get<std::uint64_t>()) /
                double(std::max<std::uint64_t>(1, r["published_total"].get<std::uint64_t>())),
            (unsigned long long)r["storage_dropped"].get<std::uint64_t>(),
            r["udp_rcvbuf_errors"].get<double>(), mib(r["db_bytes_per_robot_hour"].get<double>()),
            mib(r["db_bytes_per_robot_hour_without_frames"].get<double>()), loadavg().c_str());
        std::fflush(stdout);
        r["loadavg"] = loadavg();
        out["storage_alone"].push_back(r);
      }
    }
  }

  if (!skip_fleet) {
    std::printf(
        "\nReal-time fleet (qualm-robot --realtime, a policy and an uncertainty service per "
        "robot, one qualm-storage --frame-every %d), %.0f s windows:\n",
        frame_every, seconds);
    std::printf("%6s %8s %14s %8s %16s %8s %30s %8s %7s %7s %12s %10s %6s\n", "robots", "q/s/rob",
                "answer p50/p95", ">50ms", "sched lag p95/max", ">50ms",
                "CPU %/robot: rob pol unc sto", "cores", "lag s", "dropped", "MiB/robot-h",
                "no-frames", "aborted");
    out["fleet"] = json::array();
    for (const int n : robot_counts) {
      auto r = run_fleet(n, seconds, domain, bin, dir, model, frame_every);
      if (r.contains("error")) {
        std::printf("%6d %s\n", n, r["error"].get<std::string>().c_str());
      } else {
        const auto& c = r["cpu_pct_per_robot"];
        std::printf(
            "%6d %8.2f %6.0f / %-6.0f %7.1f%% %7.0f / %-7.0f %7.1f%% %7.1f %6.1f %6.1f %6.2f "
            "%8.2f %7.2f %7llu %12.1f %10.1f %3d/%-3d  load %s\n",
            n, r["queries_per_robot_s"].get<double>(), r["latency_p50_ms"].get<double>(),
            r["latency_p95_ms"].get<double>(), 100 * r["answers_over_50ms"].get<double>(),
            r["schedule_lag_p95_ms"].get<double>(), r["schedule_lag_max_ms"].get<double>(),
            100 * r["queries_over_50ms_behind"].get<double>(), c["robot"].get<double>(),
            c["policy"].get<double>(), c["uncertainty"].get<double>(), c["storage"].get<double>(),
            r["cpu_cores_total"].get<double>(), r["storage_lag_s"].get<double>(),
            (unsigned long long)r["storage_dropped"].get<std::uint64_t>(),
            mib(r["db_bytes_per_robot_hour"].get<double>()),
            mib(r["db_bytes_per_robot_hour_without_frames"].get<double>()),
            r["episodes_aborted"].get<int>(), r["episodes_ended"].get<int>(),
            r["loadavg"].get<std::string>().c_str());
        if (!r["abort_reason"].get<std::string>().empty()) {
          std::printf("%6s first abort: %s\n", "", r["abort_reason"].get<std::string>().c_str());
        }
      }
      std::fflush(stdout);
      out["fleet"].push_back(r);
    }
  }
  out["loadavg_end"] = loadavg();
  std::printf("\nload average at end: %s\n", loadavg().c_str());
  if (!json_path.empty()) {
    std::ofstream f(json_path);
    f << out.dump(2) << "\n";
    if (!f) {
      std::fprintf(stderr, "bench_capacity: cannot write %s\n", json_path.c_str());
      return 1;
    }
  }
  return 0;
}

}  // namespace

int main(int argc, char** argv) {
  try {
    return run(argc, argv);
  } catch (const std::exception& e) {
    std::fprintf(stderr, "bench_capacity: %s\n", e.what());
    return 1;
  }
}
