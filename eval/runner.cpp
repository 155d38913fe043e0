#include "eval/runner.hpp"

#include "base/parallel.hpp"
#include "model/layers.hpp"

#ifdef _OPENMP
#include <omp.h>
#endif

#include <chrono>
#include <fstream>
#include <map>
#include <mutex>
#include <stdexcept>

namespace qualm::eval {

void use_one_thread_per_query() {
  model::set_threads(1);
#ifdef _OPENMP
  omp_set_num_threads(1);
#endif
}

std::vector<EpisodeOutcome> read_outcomes(const std::string& path) {
  std::vector<EpisodeOutcome> out;
  std::ifstream in(path);
  std::string line;
  while (std::getline(in, line)) {
    if (line.empty()) continue;
    try {
      out.push_back(outcome_from_json(nlohmann::json::parse(line)));
    } catch (const std::exception&) {
      // A partial last line from a killed run: that episode runs again.
    }
  }
  return out;
}

std::vector<EpisodeOutcome> run_episodes(const model::Weights& weights,
                                         const sim::SceneLibrary& library,
                                         const std::vector<EpisodeSpec>& specs,
                                         const RolloutConfig& config, int threads,
                                         const std::string& jsonl_path,
                                         const std::function<void(const RunProgress&)>& progress) {
  std::map<std::string, EpisodeOutcome> done;
  for (auto& o : read_outcomes(jsonl_path)) done[o.spec.key()] = std::move(o);
  std::vector<const EpisodeSpec*> todo;
  for (const auto& s : specs) {
    if (!done.count(s.key())) todo.push_back(&s);
  }
  std::ofstream out(jsonl_path, std::ios::app);
  if (!out) throw std::runtime_error("cannot append to " + jsonl_path);

  std::mutex mutex;
  const auto start = std::chrono::steady_clock::now();
  const int already = int(specs.size() - todo.size());
  int finished = 0;
  base::parallel_for(todo.size(), threads, [&](std::size_t i) {
    use_one_thread_per_query();  // parallel over episodes, not inside one query
    EpisodeOutcome o = run_rollout(weights, library, *todo[i], config);
    std::lock_guard lock(mutex);
    out << to_json(o).dump() << '\n';
    out.flush();
    ++finished;
    const std::string key = o.spec.key();
    auto& stored = done[key] = std::move(o);
    if (progress) {
      RunProgress p;
      p.done = already + finished;
      p.total = int(specs.size());
      p.elapsed_s = std::chrono::duration<double>(std::chrono::steady_clock::now() - start).count();
      p.eta_s = p.elapsed_s / finished * double(todo.size() - std::size_t(finished));
      p.last = &stored;
      progress(p);
    }
  });

  std::vector<EpisodeOutcome> all;
  for (const auto& s : specs) all.push_back(done.at(s.key()));
  return all;
}

}  // namespace qualm::eval
