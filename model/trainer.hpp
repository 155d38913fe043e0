// Behaviour cloning of the reference VLA on expert demonstrations (demos/dataset.hpp).
//
// Samples are (demo, step) pairs; the target is the action chunk a[t : t+H], padded past
// the episode's end by repeating its last action. Both heads present in the config are
// trained jointly on one shared backbone (loss = flow MSE + L1), which is how the shipped
// `flow` and `l1` variants come from one run. AdamW, linear warm-up then cosine decay,
// global-norm gradient clipping. No image augmentation: colour or crop jitter would teach
// the backbone invariance to exactly the visual shifts (env, obj) the detector must see.
//
// With `config.waypoint_head` the backbone also learns the expert's waypoint relative to
// the TCP (demos::DemoStep::waypoint, so the dataset must record it), squashed as
// o / (|o| + 5 cm) (squash_waypoint, model/vla.hpp): linear (×20) within a few centimetres, where
// grasps are won or lost, and bounded further out. Loss = flow + L1 + waypoint_weight · MSE; the
// validation loss reported is the action part (flow + L1), comparable with models trained without
// it.
//
// Determinism: the batch of step s, its flow noise and flow times are functions of
// (seed, s) only, so a resumed run continues bit for bit (for a fixed thread and shard count).
#pragma once

#include "demos/dataset.hpp"
#include "model/config.hpp"
#include "model/vla.hpp"
#include "model/weights.hpp"

#include <cstdint>
#include <functional>
#include <memory>
#include <string>
#include <vector>

namespace qualm::model {

struct TrainConfig {
  int steps = 6000;              // optimizer steps (the schedule's length)
  double waypoint_weight = 1.0;  // weight of the waypoint loss (config.waypoint_head only)
  int batch = 32;
  int shards = 1;    // data parallelism: the batch split over this many threads (ShardedGraph)
  double lr = 1e-3;  // peak learning rate
  double min_lr_ratio = 0.05;  // cosine floor, as a fraction of lr
  int warmup = 300;            // linear warm-up steps
  double weight_decay = 0.01;  // AdamW, on matrices only (not biases, LayerNorm, positions)
  double beta1 = 0.9, beta2 = 0.95, adam_eps = 1e-8;
  double clip = 1.0;       // global gradient norm
  std::uint64_t seed = 0;  // init, split, shuffling, flow noise
  int val_demos = 8;       // held-out demos (seeded choice); 0 = no validation
  int val_every = 1000;    // steps between validation losses (and at the end)
  int val_samples = 512;   // validation samples (fixed subset)
  int log_every = 50;      // steps between progress lines / history points (0: steps/10)
  std::string checkpoint;  // checkpoint path ("" = none); optimizer state at path + ".opt"
  int checkpoint_every = 1000;
  bool resume = false;  // continue from `checkpoint`
  std::string init;     // start from these weights (fine-tuning: new optimizer and schedule)
  int stop_after = -1;  // stop after this many steps (keeping the schedule), -1 = all
  std::function<void(const std::string&)> log;  // progress lines (none if empty)
};

/// Data-parallel forward and backward: the batch split into up to `shards` near-equal parts
/// that run at once, each on its own OpenMP thread with its own Graph and gradient buffer
/// (the products inside a part then run on that one thread: nested parallelism is off), the
/// parts' losses and gradients averaged weighted by their sample counts. On two cores this
/// trains faster than one Graph whose batch-32 products are split over two threads, whose
/// threads wait on each other at every product (docs/model.md). shards = 1 is exactly Graph.
class ShardedGraph {
 public:
  ShardedGraph(const ModelConfig& config, const std::vector<TensorInfo>& layout, int max_batch,
               int shards);
  /// As Graph::run: losses of `batch` (B <= max_batch), ADDING the gradient of the mean
  /// total loss to `grads` if given.
  Losses run(const float* params, float* grads, const Batch<float>& batch);
  void set_waypoint_weight(double weight);
  int shards() const { return int(graphs_.size()); }

 private:
  std::vector<std::unique_ptr<Graph<float>>> graphs_;
  std::vector<Batch<float>> parts_;
  std::vector<AlignedVector<float>> part_grads_;  // [shards][n_params]
};

struct StepLog {
  int step = 0;
  double flow = 0, l1 = 0, waypoint = 0, total = 0;  // this step's training losses
  double lr = 0;
  double samples_per_s = 0;
  double val = -1;  // validation action loss (flow + L1) at this step, or -1
};

struct TrainResult {
  Weights weights;
  std::vector<StepLog> history;
  double val_loss = -1;      // final validation action loss (flow + L1), -1 without validation
  double samples_per_s = 0;  // mean training throughput of this run
  int steps_done = 0;
  double seconds = 0;
};

/// Trains on `demos` (the vocabulary and proprio normalisation come from the training
/// split). Throws std::runtime_error for an empty dataset, demos whose images do not
/// match `config.image_size`, or a checkpoint that does not match on resume.
TrainResult train(const std::vector<demos::Demo>& demos, ModelConfig config, const TrainConfig& t);

/// Target chunk of step t: a[t .. t+H), repeating the demo's last action past its end.
/// out F32 [H, 7].
void action_chunk(const demos::Demo& demo, int t, int H, float* out);

}  // namespace qualm::model
