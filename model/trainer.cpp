#include "model/trainer.hpp"

#include "base/time.hpp"

#include "model/layers.hpp"
#include "model/rng.hpp"
#include "model/vla.hpp"

#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <filesystem>
#include <numeric>
#include <stdexcept>

namespace qualm::model {

void action_chunk(const demos::Demo& demo, int t, int H, float* out) {
  const int n = static_cast<int>(demo.steps.size());
  for (int h = 0; h < H; ++h) {
    const auto& a = demo.steps[std::min(t + h, n - 1)].action;
    std::copy(a.begin(), a.end(), out + h * 7);
  }
}

namespace {

struct Sample {
  int demo, step;
};

bool decays(const TensorInfo& t) {
  // Matrices decay; biases, LayerNorm, positions, queries and embeddings do not.
  if (t.shape.size() < 2) return false;
  return t.name != "pos" && t.name.find(".pos") == std::string::npos &&
         t.name.find("queries") == std::string::npos && t.name != "word.emb";
}

double lr_at(const TrainConfig& t, int step) {
  if (step < t.warmup) return t.lr * double(step + 1) / double(t.warmup);
  const double p = double(step - t.warmup) / double(std::max(1, t.steps - t.warmup));
  const double cosv = 0.5 * (1 + std::cos(3.141592653589793 * std::min(1.0, p)));
  return t.lr * (t.min_lr_ratio + (1 - t.min_lr_ratio) * cosv);
}

// Fills batch entries [0, samples.size()) from the demos.
void fill_batch(Batch<float>& b, const ModelConfig& c, const Vocabulary& vocab,
                const std::vector<demos::Demo>& demos, const std::vector<Sample>& samples,
                Rng& noise_rng) {
  const int B = static_cast<int>(samples.size());
  const int ppc = c.patches_per_camera(), pd = c.patch_dim(), CP = c.cameras * ppc;
  const int Hd = c.horizon * c.action_dim;
  b.B = B;
  b.patches.resize(std::size_t(B) * CP * pd);
  b.words.resize(std::size_t(B) * c.max_words);
  b.proprio.resize(std::size_t(B) * 8);
  b.actions.resize(std::size_t(B) * Hd);
  b.noise.resize(std::size_t(B) * Hd);
  b.time.resize(B);
  b.waypoint.resize(c.waypoint_head ? std::size_t(B) * 3 : 0);
  for (int i = 0; i < B; ++i) {
    const demos::Demo& d = demos[samples[i].demo];
    const demos::DemoStep& s = d.steps[samples[i].step];
    float* p = b.patches.data() + std::size_t(i) * CP * pd;
    patchify(p, s.agentview.data(), c.image_size, c.image_size, c.patch);
    if (c.cameras > 1)
      patchify(p + std::size_t(ppc) * pd, s.wrist.data(), c.image_size, c.image_size, c.patch);
    const auto ids = vocab.encode(d.instruction, c.max_words);
    std::copy(ids.begin(), ids.end(), b.words.begin() + std::size_t(i) * c.max_words);
    for (int k = 0; k < 8; ++k)
      b.proprio[std::size_t(i) * 8 + k] = (s.proprio[k] - c.proprio_mean[k]) / c.proprio_std[k];
    action_chunk(d, samples[i].step, c.horizon, b.actions.data() + std::size_t(i) * Hd);
    for (int k = 0; k < Hd; ++k) b.noise[std::size_t(i) * Hd + k] = float(noise_rng.normal());
    b.time[i] = float(noise_rng.uniform());
    if (c.waypoint_head) {
      const auto y = squash_waypoint(s.waypoint);
      std::copy(y.begin(), y.end(), b.waypoint.begin() + std::size_t(i) * 3);
    }
  }
}

// Samples [from, from + count) of `b` as a batch of its own.
void slice_batch(const Batch<float>& b, int from, int count, Batch<float>& out) {
  auto slice = [&](const auto& src, auto& dst) {
    const std::size_t per = src.size() / std::size_t(b.B);
    dst.assign(src.begin() + std::size_t(from) * per,
               src.begin() + std::size_t(from + count) * per);
  };
  out.B = count;
  slice(b.patches, out.patches);
  slice(b.words, out.words);
  slice(b.proprio, out.proprio);
  slice(b.actions, out.actions);
  slice(b.noise, out.noise);
  slice(b.time, out.time);
  slice(b.waypoint, out.waypoint);
}

}  // namespace

ShardedGraph::ShardedGraph(const ModelConfig& config, const std::vector<TensorInfo>& layout,
                           int max_batch, int shards) {
  if (shards < 1 || max_batch < 1)
    throw std::runtime_error("ShardedGraph: shards and batch must be >= 1");
  shards = std::min(shards, max_batch);
  std::size_t n = 0;
  for (const auto& t : layout) n = std::max(n, std::size_t(t.offset + t.size()));
  const int per = (max_batch + shards - 1) / shards;
  for (int s = 0; s < shards; ++s)
    graphs_.push_back(std::make_unique<Graph<float>>(config, layout, per));
  parts_.resize(shards);
  if (shards > 1) part_grads_.assign(shards, AlignedVector<float>(n));
}

void ShardedGraph::set_waypoint_weight(double weight) {
  for (auto& g : graphs_) g->set_waypoint_weight(weight);
}

Losses ShardedGraph::run(const float* params, float* grads, const Batch<float>& batch) {
  if (graphs_.size() == 1) return graphs_[0]->run(params, grads, batch);
  // Near-equal parts: the first B % S get one sample more.
  const int S = std::min(int(graphs_.size()), batch.B), base = batch.B / S, extra = batch.B % S;
  std::vector<int> count(S);
  for (int s = 0, from = 0; s < S; from += count[s], ++s) {
    count[s] = base + (s < extra ? 1 : 0);
    slice_batch(batch, from, count[s], parts_[s]);
  }
  std::vector<Losses> losses(S);
#pragma omp parallel for schedule(static, 1) num_threads(S)
  for (int s = 0; s < S; ++s) {
    float* g = nullptr;
    if (grads) {
      std::fill(part_grads_[s].begin(), part_grads_[s].end(), 0.0f);
      g = part_grads_[s].data();
    }
    losses[s] = graphs_[s]->run(params, g, parts_[s]);
  }
  // Each part's losses are means over its samples, so the batch's are their count-weighted
  // mean, and so is the gradient.
  Losses mean;
  for (int s = 0; s < S; ++s) {
    const double w = double(count[s]) / batch.B;
    mean.flow += w * losses[s].flow;
    mean.l1 += w * losses[s].l1;
    mean.waypoint += w * losses[s].waypoint;
    mean.total += w * losses[s].total;
  }
  if (grads) {
    const std::int64_t n = std::int64_t(part_grads_[0].size());
#pragma omp parallel for schedule(static) num_threads(threads())
    for (std::int64_t i = 0; i < n; ++i) {
      float sum = 0;
      for (int s = 0; s < S; ++s) sum += float(count[s]) / float(batch.B) * part_grads_[s][i];
      grads[i] += sum;
    }
  }
  return mean;
}

TrainResult train(const std::vector<demos::Demo>& demos, ModelConfig config, const TrainConfig& t) {
  if (demos.empty()) throw std::runtime_error("train: the dataset has no demos");
  if (t.steps < 1 || t.batch < 1) throw std::runtime_error("train: steps and batch must be >= 1");
  for (std::size_t i = 0; i < demos.size(); ++i) {
    const auto& d = demos[i];
    if (d.steps.empty())
      throw std::runtime_error("train: demo " + std::to_string(i) + " has no steps");
    const std::size_t px = std::size_t(config.image_size) * config.image_size * 3;
    if (d.image_width != config.image_size || d.image_height != config.image_size)
      throw std::runtime_error("train: demo " + std::to_string(i) + " has " +
                               std::to_string(d.image_width) + "x" +
                               std::to_string(d.image_height) + " images, the model expects " +
                               std::to_string(config.image_size));
    if (config.waypoint_head && !d.has_waypoints)
      throw std::runtime_error("train: demo " + std::to_string(i) +
                               " has no expert waypoints (the waypoint loss needs a dataset "
                               "written by this version of `qualm dataset`)");
    for (const auto& s : d.steps)
      if (s.agentview.size() != px || s.wrist.size() != px)
        throw std::runtime_error("train: demo " + std::to_string(i) +
                                 " has a step with a wrong image size");
  }

  // Held-out split (seeded), vocabulary and proprio statistics from the training demos.
  std::vector<int> order(demos.size());
  std::iota(order.begin(), order.end(), 0);
  Rng split_rng(Rng::mix(t.seed, 0x5e11));
  for (int i = int(order.size()) - 1; i > 0; --i)
    std::swap(order[i], order[split_rng.below(i + 1)]);
  const int n_val = int(demos.size()) > t.val_demos ? t.val_demos : 0;
  std::vector<int> val_ids(order.begin(), order.begin() + n_val),
      train_ids(order.begin() + n_val, order.end());
  std::sort(val_ids.begin(), val_ids.end());
  std::sort(train_ids.begin(), train_ids.end());

  std::vector<std::string> instr;
  std::array<double, 8> sum{}, sum2{};
  double count = 0;
  std::vector<Sample> train_samples, val_samples;
  for (int id : train_ids) {
    instr.push_back(demos[id].instruction);
    for (int s = 0; s < int(demos[id].steps.size()); ++s) {
      train_samples.push_back({id, s});
      for (int k = 0; k < 8; ++k) {
        const double v = demos[id].steps[s].proprio[k];
        sum[k] += v;
        sum2[k] += v * v;
      }
      count += 1;
    }
  }
  for (int id : val_ids)
    for (int s = 0; s < int(demos[id].steps.size()); ++s) val_samples.push_back({id, s});
  if (!val_samples.empty() && int(val_samples.size()) > t.val_samples) {
    Rng r(Rng::mix(t.seed, 0x7a1));
    for (int i = int(val_samples.size()) - 1; i > 0; --i)
      std::swap(val_samples[i], val_samples[r.below(i + 1)]);
    val_samples.resize(t.val_samples);
  }
  for (int k = 0; k < 8; ++k) {
    const double m = sum[k] / count;
    const double var = std::max(0.0, sum2[k] / count - m * m);
    config.proprio_mean[k] = float(m);
    config.proprio_std[k] = float(std::max(std::sqrt(var), 1e-3));
  }
  const Vocabulary vocab = Vocabulary::build(instr);

  TrainResult result;
  Weights& w = result.weights;
  if (!t.init.empty()) {
    // Fine-tuning: the start model keeps its input normalisation (its proprio statistics)
    // and must have this architecture and vocabulary.
    Weights start = Weights::load(t.init);
    ModelConfig same = config;
    same.proprio_mean = start.config.proprio_mean;
    same.proprio_std = start.config.proprio_std;
    if (nlohmann::json(start.config) != nlohmann::json(same))
      throw std::runtime_error("train: --init '" + t.init +
                               "' has another architecture than the flags ask for");
    if (start.vocab.words() != vocab.words())
      throw std::runtime_error("train: --init '" + t.init +
                               "' was trained on other instructions (vocabulary differs)");
    config = same;
    w = std::move(start);
  } else {
    w = Weights::init(config, vocab, Rng::mix(t.seed, 0x1417));
  }
  const std::size_t n = w.data.size();
  AlignedVector<float> m(n, 0.0f), v(n, 0.0f), grad(n);
  std::vector<char> decay(n, 0);
  for (const auto& ti : w.tensors)
    if (decays(ti)) std::fill(decay.begin() + ti.offset, decay.begin() + ti.offset + ti.size(), 1);

  int start = 0;
  const std::string opt_path = t.checkpoint + ".opt";
  if (t.resume) {
    if (t.checkpoint.empty()) throw std::runtime_error("train: --resume needs a checkpoint path");
    nlohmann::json meta;
    Weights ck = Weights::load(t.checkpoint, &meta);
    if (nlohmann::json(ck.config) != nlohmann::json(w.config) ||
        ck.vocab.words() != w.vocab.words())
      throw std::runtime_error("train: checkpoint '" + t.checkpoint +
                               "' was made with another config or dataset; not resuming");
    AlignedVector<float> opt;
    nlohmann::json h = read_tensor_file(opt_path, opt);
    if (h.value("kind", "") != "qualm-adamw" || opt.size() != 2 * n)
      throw std::runtime_error("train: optimizer state '" + opt_path +
                               "' does not match the checkpoint");
    start = h.at("step").get<int>();
    if (meta.value("step", -1) != start)
      throw std::runtime_error("train: checkpoint and optimizer state are from different steps");
    w.data = std::move(ck.data);
    std::copy(opt.begin(), opt.begin() + n, m.begin());
    std::copy(opt.begin() + n, opt.end(), v.begin());
  }

  auto save_checkpoint = [&](int step) {
    if (t.checkpoint.empty()) return;
    w.save(t.checkpoint, {{"step", step}, {"kind", "checkpoint"}});
    AlignedVector<float> opt(2 * n);
    std::copy(m.begin(), m.end(), opt.begin());
    std::copy(v.begin(), v.end(), opt.begin() + n);
    std::vector<TensorInfo> ts{{"adam.m", {int(n)}, 0}, {"adam.v", {int(n)}, std::int64_t(n)}};
    write_tensor_file(opt_path, {{"kind", "qualm-adamw"}, {"step", step}}, ts, opt.data());
  };

  threads();  // applies QUALM_MODEL_THREADS / set_threads to Eigen
  const int B = t.batch;
  ShardedGraph graph(config, w.tensors, B, t.shards);
  graph.set_waypoint_weight(t.waypoint_weight);
  Batch<float> batch;

  auto validate = [&]() -> double {
    if (val_samples.empty()) return -1;
    Rng r(Rng::mix(t.seed, 0xa11d));  // the same noise at every validation
    double total = 0;
    int seen = 0;
    for (std::size_t i = 0; i < val_samples.size(); i += B) {
      std::vector<Sample> part(val_samples.begin() + i,
                               val_samples.begin() + std::min(val_samples.size(), i + B));
      fill_batch(batch, config, vocab, demos, part, r);
      total += graph.run(w.data.data(), nullptr, batch).action() * double(part.size());
      seen += int(part.size());
    }
    return total / seen;
  };

  // Batch of step s: samples s·B .. s·B + B − 1 of the epoch-wise shuffled sample list.
  const std::int64_t ns = std::int64_t(train_samples.size());
  std::int64_t perm_epoch = -1;
  std::vector<int> perm(ns);
  auto sample_at = [&](std::int64_t g) {
    const std::int64_t epoch = g / ns;
    if (epoch != perm_epoch) {
      std::iota(perm.begin(), perm.end(), 0);
      Rng r(Rng::mix(t.seed, 0xe90c + std::uint64_t(epoch)));
      for (std::int64_t i = ns - 1; i > 0; --i) std::swap(perm[i], perm[r.below(i + 1)]);
      perm_epoch = epoch;
    }
    return train_samples[perm[g % ns]];
  };

  const int end = t.stop_after >= 0 ? std::min(t.steps, start + t.stop_after) : t.steps;
  const int log_every = t.log_every > 0 ? t.log_every : std::max(1, t.steps / 10);
  const auto t0 = std::chrono::steady_clock::now();
  auto window_start = t0;
  int window_steps = 0;
  std::vector<Sample> chosen(B);
  for (int step = start; step < end; ++step) {
    for (int i = 0; i < B; ++i) chosen[i] = sample_at(std::int64_t(step) * B + i);
    Rng noise_rng(Rng::mix(t.seed, 0xf10u + (std::uint64_t(step) << 20)));
    fill_batch(batch, config, vocab, demos, chosen, noise_rng);
    std::fill(grad.begin(), grad.end(), 0.0f);
    const Losses L = graph.run(w.data.data(), grad.data(), batch);
    if (!std::isfinite(L.total))
      throw std::runtime_error("train: loss is not finite at step " + std::to_string(step) +
                               "; lower --lr");

    // Global-norm clipping, then AdamW.
    double norm2 = 0;
    for (float g : grad) norm2 += double(g) * g;
    const double norm = std::sqrt(norm2);
    const float scale = norm > t.clip ? float(t.clip / norm) : 1.0f;
    const double lr = lr_at(t, step);
    const int ts = step + 1;
    const float b1 = float(t.beta1), b2 = float(t.beta2);
    const float c1 = float(1.0 / (1.0 - std::pow(t.beta1, ts))),
                c2 = float(1.0 / (1.0 - std::pow(t.beta2, ts)));
    const float flr = float(lr), fwd = float(t.weight_decay), feps = float(t.adam_eps);
    float* p = w.data.data();
#pragma omp parallel for schedule(static) num_threads(threads())
    for (std::int64_t i = 0; i < std::int64_t(n); ++i) {
      const float g = grad[i] * scale;
      m[i] = b1 * m[i] + (1 - b1) * g;
      v[i] = b2 * v[i] + (1 - b2) * g * g;
      const float upd = (m[i] * c1) / (std::sqrt(v[i] * c2) + feps);
      p[i] -= flr * (upd + (decay[i] ? fwd * p[i] : 0.0f));
    }
    ++window_steps;

    const bool last = step + 1 == end;
    const bool log_now = step == start || (step + 1) % log_every == 0 || last;
    const bool val_now =
        !val_samples.empty() && ((step + 1) % t.val_every == 0 || step + 1 == t.steps);
    if (log_now || val_now) {
      const auto now = std::chrono::steady_clock::now();
      const double dt = std::chrono::duration<double>(now - window_start).count();
      const double sps = dt > 0 ? window_steps * B / dt : 0;
      window_start = now;
      window_steps = 0;
      StepLog s{step, L.flow, L.l1, L.waypoint, L.total, lr, sps, val_now ? validate() : -1.0};
      if (val_now) result.val_loss = s.val;
      result.history.push_back(s);
      if (t.log) {
        const double elapsed = std::chrono::duration<double>(now - t0).count();
        const double done = step + 1 - start;
        const double eta = elapsed / done * (end - step - 1);
        char line[256];
        std::snprintf(line, sizeof line,
                      "step %6d/%d  loss %.4f (flow %.4f l1 %.4f wp %.4f)  lr %.2e  "
                      "%.1f samples/s  elapsed %s  ETA %s%s",
                      step + 1, t.steps, L.total, L.flow, L.l1, L.waypoint, lr, sps,
                      base::format_duration(elapsed).c_str(), base::format_duration(eta).c_str(),
                      s.val >= 0 ? ("  val " + std::to_string(s.val)).c_str() : "");
        t.log(line);
      }
    }
    if (!t.checkpoint.empty() && ((step + 1) % t.checkpoint_every == 0 || last))
      save_checkpoint(step + 1);
  }
  result.steps_done = end - start;
  result.seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  result.samples_per_s = result.seconds > 0 ? result.steps_done * double(B) / result.seconds : 0;
  if (result.val_loss < 0 && !val_samples.empty() && end == t.steps) result.val_loss = validate();
  return result;
}

}  // namespace qualm::model
