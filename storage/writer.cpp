#include "storage/writer.hpp"

#include "uq/uncertainty.hpp"

#include <sqlite3.h>

#include <algorithm>
#include <cmath>
#include <functional>
#include <set>
#include <stdexcept>
#include <type_traits>

namespace qualm::storage {

struct EpisodeWriter::Statements {
  explicit Statements(Database& db)
      : robot(
            db.prepare("INSERT INTO robots VALUES (?1, ?2, ?2) ON CONFLICT(robot_id) DO UPDATE SET "
                       "last_seen_ns = max(last_seen_ns, excluded.last_seen_ns)")),
        model(db.prepare(
            "INSERT OR IGNORE INTO models (model_id, head, horizon, action_dim, samples, sigma, "
            "first_seen_ns, build_isa, cpu_model) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9)")),
        start(db.prepare(
            "INSERT INTO episodes (episode_id, robot_id, suite, shift, task, seed, instruction, "
            "max_steps, model_id, started_ns) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10) "
            "ON CONFLICT(episode_id) DO UPDATE SET robot_id = excluded.robot_id, "
            "suite = excluded.suite, shift = excluded.shift, task = excluded.task, "
            "seed = excluded.seed, instruction = excluded.instruction, "
            "max_steps = excluded.max_steps, model_id = excluded.model_id, "
            "started_ns = excluded.started_ns WHERE started_ns IS NOT excluded.started_ns "
            "OR suite IS NOT excluded.suite OR max_steps IS NOT excluded.max_steps")),
        // An end may arrive before its start (different topics): create a placeholder row.
        end_placeholder(
            db.prepare("INSERT OR IGNORE INTO episodes (episode_id, robot_id) VALUES (?1, ?2)")),
        end(db.prepare("UPDATE episodes SET ended_ns = ?2, outcome = ?3, length = ?4, reason = ?5 "
                       "WHERE episode_id = ?1 AND (ended_ns IS NOT ?2 OR outcome IS NOT ?3 OR "
                       "length IS NOT ?4 OR reason IS NOT ?5)")),
        step(db.prepare(
            "INSERT OR IGNORE INTO steps (episode_id, step, query, stamp_ns, u_perturbation, "
            "window_perturbation, max_perturbation, threshold_perturbation, alert_perturbation, "
            "sampling_valid, u_sampling, window_sampling, max_sampling, threshold_sampling, "
            "alert_sampling, consistency_valid, u_consistency, window_consistency, "
            "max_consistency, threshold_consistency, alert_consistency, fused_valid, u_fused, "
            "window_fused, max_fused, threshold_fused, alert_fused) VALUES (?1, ?2, ?3, ?4, ?5, "
            "?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, ?15, ?16, ?17, ?18, ?19, ?20, ?21, ?22, "
            "?23, ?24, ?25, ?26, ?27)")),
        chunk(db.prepare(
            "INSERT OR IGNORE INTO chunks (episode_id, step, model_id, head, horizon, action_dim, "
            "samples, sigma, inference_ms, nominal, perturbed, sampled, build_isa, cpu_model, "
            "model_threads) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13, ?14, "
            "?15)")),
        observation(db.prepare("INSERT OR IGNORE INTO observations VALUES (?1, ?2, ?3, ?4)")),
        frame(db.prepare("INSERT OR IGNORE INTO frames VALUES (?1, ?2, ?3, ?4, ?5, ?6)")),
        alert(db.prepare("INSERT OR IGNORE INTO alerts VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)")),
        counter(db.prepare(
            "INSERT INTO ingest_counters VALUES (?1, ?2) ON CONFLICT(name) DO UPDATE SET "
            "value = value + excluded.value")),
        max_steps(db.prepare("SELECT max_steps FROM episodes WHERE episode_id = ?1")),
        summary(db.prepare(
            "UPDATE episodes SET "
            "queries = (SELECT count(*) FROM steps WHERE episode_id = ?1), "
            "missing_queries = coalesce((SELECT max(query) + 1 - count(*) FROM steps "
            "  WHERE episode_id = ?1), 0), "
            "score_perturbation = (SELECT max(window_perturbation) FROM steps "
            "  WHERE episode_id = ?1), "
            "score_sampling = (SELECT max(window_sampling) FROM steps "
            "  WHERE episode_id = ?1 AND sampling_valid), "
            "early_perturbation = (SELECT max(window_perturbation) FROM steps "
            "  WHERE episode_id = ?1 AND step < ?2), "
            "early_sampling = (SELECT max(window_sampling) FROM steps "
            "  WHERE episode_id = ?1 AND sampling_valid AND step < ?2), "
            "score_consistency = (SELECT max(window_consistency) FROM steps "
            "  WHERE episode_id = ?1 AND consistency_valid), "
            "early_consistency = (SELECT max(window_consistency) FROM steps "
            "  WHERE episode_id = ?1 AND consistency_valid AND step < ?2), "
            "score_fused = (SELECT max(window_fused) FROM steps "
            "  WHERE episode_id = ?1 AND fused_valid), "
            "early_fused = (SELECT max(window_fused) FROM steps "
            "  WHERE episode_id = ?1 AND fused_valid AND step < ?2), "
            "alerted = EXISTS (SELECT 1 FROM alerts WHERE episode_id = ?1), "
            "first_alert_step = (SELECT min(step) FROM alerts WHERE episode_id = ?1), "
            "missing_chunks = (SELECT count(*) FROM steps s WHERE s.episode_id = ?1 "
            "  AND NOT EXISTS (SELECT 1 FROM chunks c "
            "    WHERE c.episode_id = ?1 AND c.step = s.step)), "
            "missing_observations = (SELECT count(*) FROM steps s WHERE s.episode_id = ?1 "
            "  AND NOT EXISTS (SELECT 1 FROM observations o "
            "    WHERE o.episode_id = ?1 AND o.step = s.step)), "
            "build_isa = coalesce(build_isa, (SELECT build_isa FROM chunks "
            "  WHERE episode_id = ?1 AND build_isa <> '' LIMIT 1)), "
            "cpu_model = coalesce(cpu_model, (SELECT cpu_model FROM chunks "
            "  WHERE episode_id = ?1 AND build_isa <> '' LIMIT 1)), "
            "model_threads = coalesce(model_threads, (SELECT model_threads FROM chunks "
            "  WHERE episode_id = ?1 AND build_isa <> '' LIMIT 1)) "
            "WHERE episode_id = ?1")),
        missing(db.prepare("SELECT missing_chunks, missing_observations FROM episodes "
                           "WHERE episode_id = ?1")) {}

  Statement robot, model, start, end_placeholder, end, step, chunk, observation, frame, alert,
      counter, max_steps, summary, missing;
};

Result<std::unique_ptr<EpisodeWriter>> EpisodeWriter::open(const std::string& path,
                                                           WriterOptions options) {
  auto db = Database::open(path, OpenMode::kReadWrite);
  if (!db.ok()) return db.status();
  try {
    return std::unique_ptr<EpisodeWriter>(new EpisodeWriter(std::move(db).value(), options));
  } catch (const std::exception& e) {
    return Status::Error(path + ": " + e.what());
  }
}

EpisodeWriter::EpisodeWriter(std::unique_ptr<Database> db, WriterOptions options)
    : db_(std::move(db)),
      statements_(std::make_unique<Statements>(*db_)),
      options_(options),
      path_(db_->path()) {
  thread_ = std::thread([this] { loop(); });
}

EpisodeWriter::~EpisodeWriter() {
  {
    std::lock_guard lock(mutex_);
    stopping_ = true;
  }
  wake_.notify_all();
  thread_.join();
  statements_.reset();  // finalize before the connection closes
}

void EpisodeWriter::put(Record record) {
  {
    std::lock_guard lock(mutex_);
    queue_.push_back(std::move(record));
    ++put_count_;
    ++stats_.enqueued;
    if (int(queue_.size()) < options_.max_batch) return;
  }
  wake_.notify_one();
}

Status EpisodeWriter::flush() {
  std::unique_lock lock(mutex_);
  const std::uint64_t target = put_count_;
  flush_target_ = std::max(flush_target_, target);
  wake_.notify_one();
  done_.wait(lock, [&] { return committed_count_ >= target; });
  Status error = pending_error_;
  pending_error_ = Status::Ok();
  return error;
}

WriterStats EpisodeWriter::stats() const {
  std::lock_guard lock(mutex_);
  return stats_;
}

void EpisodeWriter::loop() {
  std::deque<Record> batch;
  for (;;) {
    {
      std::unique_lock lock(mutex_);
      // Wait for a full batch, a flush (someone waiting on done_), the delay, or stop.
      wake_.wait_for(lock, options_.max_delay, [&] {
        return stopping_ || int(queue_.size()) >= options_.max_batch ||
               flush_target_ > committed_count_;
      });
      if (queue_.empty()) {
        if (stopping_) return;
        continue;
      }
      const std::size_t n = std::min<std::size_t>(queue_.size(), std::size_t(options_.max_batch));
      batch.assign(std::make_move_iterator(queue_.begin()),
                   std::make_move_iterator(queue_.begin() + std::ptrdiff_t(n)));
      queue_.erase(queue_.begin(), queue_.begin() + std::ptrdiff_t(n));
    }
    const std::size_t n = batch.size();
    write_batch(batch);
    {
      std::lock_guard lock(mutex_);
      committed_count_ += n;
    }
    done_.notify_all();
  }
}

namespace {

void bind_floats(Statement& st, int index, const std::vector<float>& v) {
  const auto bytes = as_bytes(v);
  st.bind_blob(index, bytes.data(), bytes.size());
}

// `null_when_invalid`: the newer methods store NULL where they were not scored (a query
// without overlap, no fused reference); sampling keeps its zeros and sampling_valid.
void bind_scores(Statement& st, int first, const MethodScores& m, bool null_when_invalid = false) {
  if (null_when_invalid && !m.valid) {
    for (int i = 0; i < 5; ++i) st.bind_null(first + i);
    return;
  }
  st.bind(first, m.chunk).bind(first + 1, m.window).bind(first + 2, m.running_max);
  // +inf (uncalibrated) is stored as NULL: SQLite has no portable infinity in JSON/CSV.
  if (std::isfinite(m.threshold)) {
    st.bind(first + 3, m.threshold);
  } else {
    st.bind_null(first + 3);
  }
  st.bind(first + 4, int(m.alert));
}

}  // namespace

namespace {

// What the database cannot hold meaningfully, refused before any row is written: the
// service validates topic samples, but the writer also takes records from replay and
// tools, and one bad record must not cost its batch.
void check_record(const Record& record) {
  auto need = [](bool ok, const char* what) {
    if (!ok) throw std::invalid_argument(std::string("record refused: ") + what);
  };
  std::visit(
      [&](const auto& r) {
        using R = std::decay_t<decltype(r)>;
        if constexpr (std::is_same_v<R, CounterRecord>) {
          need(!r.name.empty(), "counter without a name");
        } else {
          need(!r.episode_id.empty(), "empty episode_id");
          if constexpr (std::is_same_v<R, EpisodeStartRecord>) {
            need(!r.robot_id.empty(), "episode start without robot_id");
            need(r.max_steps > 0, "max_steps must be positive");
          } else if constexpr (std::is_same_v<R, EpisodeEndRecord>) {
            need(!r.robot_id.empty(), "episode end without robot_id");
            need(r.length >= 0, "negative length");
          } else {
            need(r.step >= 0, "negative step");
          }
        }
      },
      record);
}

}  // namespace

void EpisodeWriter::write_batch(std::deque<Record>& batch) {
  Statements& s = *statements_;
  std::set<std::string> touched;
  std::uint64_t written = 0, duplicates = 0, rows = 0, failed = 0;
  std::string first_failure;
  sqlite3* raw = db_->raw();
  auto changed = [&](Statement& st) {
    st.run();
    const int n = sqlite3_changes(raw);
    rows += std::uint64_t(n);
    return n > 0;
  };
  auto seen = [&](const std::string& robot, std::uint64_t stamp) {
    if (robot.empty()) return;
    s.robot.bind(1, robot).bind(2, stamp);
    s.robot.run();
  };
  // Writes one record's rows; throws on a refused record or an SQL error.
  auto write_one = [&](const Record& record) {
    check_record(record);
    bool fresh = false;
    if (const auto* r = std::get_if<EpisodeStartRecord>(&record)) {
      seen(r->robot_id, r->stamp_ns);
      s.start.bind(1, r->episode_id).bind(2, r->robot_id).bind(3, r->suite).bind(4, r->shift);
      s.start.bind(5, r->task).bind(6, r->seed).bind(7, r->instruction).bind(8, r->max_steps);
      s.start.bind(9, r->model_id).bind(10, r->stamp_ns);
      fresh = changed(s.start);
      touched.insert(r->episode_id);
    } else if (const auto* r = std::get_if<EpisodeEndRecord>(&record)) {
      seen(r->robot_id, r->stamp_ns);
      s.end_placeholder.bind(1, r->episode_id).bind(2, r->robot_id);
      s.end_placeholder.run();
      s.end.bind(1, r->episode_id).bind(2, r->stamp_ns).bind(3, r->outcome);
      s.end.bind(4, r->length).bind(5, r->reason);
      fresh = changed(s.end);
      touched.insert(r->episode_id);
    } else if (const auto* r = std::get_if<StepRecord>(&record)) {
      s.step.bind(1, r->episode_id).bind(2, r->step).bind(3, r->query).bind(4, r->stamp_ns);
      bind_scores(s.step, 5, r->perturbation);
      s.step.bind(10, int(r->sampling.valid));
      bind_scores(s.step, 11, r->sampling);
      s.step.bind(16, int(r->consistency.valid));
      bind_scores(s.step, 17, r->consistency, true);
      s.step.bind(22, int(r->fused.valid));
      bind_scores(s.step, 23, r->fused, true);
      fresh = changed(s.step);
      if (fresh) touched.insert(r->episode_id);
    } else if (const auto* r = std::get_if<ChunkRecord>(&record)) {
      s.model.bind(1, r->model_id).bind(2, r->head).bind(3, r->horizon).bind(4, r->action_dim);
      s.model.bind(5, r->samples).bind(6, r->sigma).bind(7, r->stamp_ns);
      s.model.bind(8, r->build_isa).bind(9, r->cpu_model);
      s.model.run();
      s.chunk.bind(1, r->episode_id).bind(2, r->step).bind(3, r->model_id).bind(4, r->head);
      s.chunk.bind(5, r->horizon).bind(6, r->action_dim).bind(7, r->samples).bind(8, r->sigma);
      s.chunk.bind(9, r->inference_ms);
      bind_floats(s.chunk, 10, r->nominal);
      bind_floats(s.chunk, 11, r->perturbed);
      bind_floats(s.chunk, 12, r->sampled);
      s.chunk.bind(13, r->build_isa).bind(14, r->cpu_model).bind(15, r->model_threads);
      fresh = changed(s.chunk);
      if (fresh) touched.insert(r->episode_id);
    } else if (const auto* r = std::get_if<ObservationRecord>(&record)) {
      seen(r->robot_id, r->stamp_ns);
      s.observation.bind(1, r->episode_id).bind(2, r->step).bind(3, r->stamp_ns);
      bind_floats(s.observation, 4, r->proprio);
      fresh = changed(s.observation);
      for (const auto& f : r->frames) {
        s.frame.bind(1, r->episode_id).bind(2, r->step).bind(3, f.camera).bind(4, f.width);
        s.frame.bind(5, f.height).bind_blob(6, f.png.data(), f.png.size());
        fresh = changed(s.frame) || fresh;
      }
      if (fresh) touched.insert(r->episode_id);
    } else if (const auto* r = std::get_if<AlertRecord>(&record)) {
      s.alert.bind(1, r->episode_id).bind(2, r->method).bind(3, r->robot_id).bind(4, r->step);
      s.alert.bind(5, r->score).bind(6, r->threshold).bind(7, r->alpha).bind(8, r->stamp_ns);
      fresh = changed(s.alert);
      if (fresh) touched.insert(r->episode_id);
    } else if (const auto* r = std::get_if<CounterRecord>(&record)) {
      s.counter.bind(1, r->name).bind(2, r->delta);
      fresh = changed(s.counter);
    }
    return fresh;
  };
  // A savepoint per record (and per episode summary): what fails is undone alone and
  // counted, and the batch commits the rest, so one robot's bad record cannot cost the
  // others theirs.
  auto alone = [&](const std::function<void()>& work) {
    const std::uint64_t rows_before = rows;
    db_->exec("SAVEPOINT record");
    try {
      work();
      db_->exec("RELEASE record");
      return true;
    } catch (const std::exception& e) {
      db_->exec("ROLLBACK TO record; RELEASE record");
      rows = rows_before;
      ++failed;
      if (first_failure.empty()) first_failure = e.what();
      return false;
    }
  };

  try {
    db_->exec("BEGIN");
    for (const Record& record : batch) {
      const std::set<std::string> touched_before = touched;
      bool fresh = false;
      if (alone([&] { fresh = write_one(record); })) {
        (fresh ? written : duplicates) += 1;
      } else {
        touched = touched_before;
      }
    }
    // The fleet totals of steps without their stream samples are kept in ingest_counters
    // by adding each summary's change, so they always equal the sum over episodes: a chunk
    // that arrives after its step takes its count back, a redelivery changes nothing.
    std::int64_t missing_chunks = 0, missing_observations = 0;
    const auto read_missing = [&](const std::string& episode, int sign, std::int64_t& chunks,
                                  std::int64_t& observations) {
      s.missing.bind(1, episode);
      if (s.missing.step()) {
        chunks += sign * s.missing.int64(0);
        observations += sign * s.missing.int64(1);
      }
      s.missing.reset();
    };
    for (const auto& episode : touched) {
      std::int64_t chunks = 0, observations = 0;
      const bool ok = alone([&] {
        int max_steps = 0;
        s.max_steps.bind(1, episode);
        if (s.max_steps.step()) max_steps = int(s.max_steps.int64(0));
        s.max_steps.reset();
        read_missing(episode, -1, chunks, observations);
        s.summary.bind(1, episode)
            .bind(2, uq::early_step_limit(std::max(0, max_steps), options_.early_fraction));
        s.summary.run();
        read_missing(episode, +1, chunks, observations);
      });
      if (ok) {
        missing_chunks += chunks;
        missing_observations += observations;
      }
    }
    for (const auto& [name, delta] : {std::pair{"missing_chunks", missing_chunks},
                                      std::pair{"missing_observations", missing_observations}}) {
      if (delta == 0) continue;
      s.counter.bind(1, std::string(name)).bind(2, delta);
      s.counter.run();
    }
    db_->exec("COMMIT");
    std::lock_guard lock(mutex_);
    stats_.written += written;
    stats_.duplicates += duplicates;
    stats_.rows += rows;
    stats_.failed += failed;
    ++stats_.batches;
    if (failed) {
      stats_.last_error = first_failure;
      if (pending_error_.ok()) {
        pending_error_ = Status::Error(path_ + ": " + std::to_string(failed) + " of " +
                                       std::to_string(batch.size()) +
                                       " records failed and were not stored (the rest of the "
                                       "batch was): " +
                                       first_failure);
      }
    }
  } catch (const std::exception& e) {
    sqlite3_exec(raw, "ROLLBACK", nullptr, nullptr, nullptr);
    std::lock_guard lock(mutex_);
    ++stats_.errors;
    stats_.last_error = e.what();
    if (pending_error_.ok()) {
      pending_error_ = Status::Error(path_ + ": a batch of " + std::to_string(batch.size()) +
                                     " records was rolled back: " + e.what());
    }
  }
  batch.clear();
}

}  // namespace qualm::storage
