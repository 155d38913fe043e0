// The reference VLA: backbone (patch / word / proprio tokens → pre-LN transformer), a
// flow-matching action expert and an L1-regression head; the uncertainty query.
//
// Split as MuJoCo splits mjModel / mjData: `Weights` (model/weights.hpp) is constant,
// `InferenceState` holds one episode's perturbation noise, random stream and scratch
// buffers. `query()` reads a Weights and writes only its InferenceState, so one loaded
// model can serve many robots from many threads (one state per robot).
//
// Backbone tokens, per sequence (T = cameras·P + KT + max_words + 1):
//   [agentview patches P][wrist patches P][keypoints KT][instruction words max_words][proprio 1]
// KT = cameras with the keypoint stem (config.keypoints > 0: per camera, conv · GELU ·
// conv · spatial softmax → expected (x, y) of each feature map → linear → one token), else 0.
// Each block:  x += proj(attn(LN1(x)));  x += fc2(gelu(fc1(LN2(x))) + eps)
// where eps is the perturbation at site `backbone.<l>.mlp.hidden` (zero for the nominal).
//
// Heads (H action tokens of width D, head_layers blocks of self-attention among the
// action tokens, cross-attention to the backbone tokens, MLP; then LN and a linear to d):
//   flow: token h = action_in(x_t[h]) + gelu(time(sin/cos features of t)) + pos[h];
//         predicts the velocity v(x_t, t) of the rectified flow x_t = (1−t)·x0 + t·a,
//         trained on |v − (a − x0)|²; inference integrates 10 Euler steps from x0 ~ N(0, I)
//         (nominal and perturbed chunks: scaled by QueryConfig::start_noise_scale).
//   l1:   token h = queries[h]; predicts the chunk directly; trained on |â − a|₁.
// Auxiliary (config.waypoint_head, training only): a linear D → 3 on the proprio token's
// final state predicts the expert's waypoint relative to the TCP (squash_waypoint).
#pragma once

#include "model/aligned.hpp"
#include "model/config.hpp"
#include "model/weights.hpp"

#include <array>
#include <cstdint>
#include <functional>
#include <memory>
#include <span>
#include <string>
#include <vector>

namespace qualm::model {

enum class Head { flow, l1 };
Head parse_head(const std::string& name);  // "flow" | "l1"; throws std::invalid_argument
const char* head_name(Head h);

/// One control query's input (the Observation topic, idl/qualm.idl, images already decoded).
struct Observation {
  const std::uint8_t* agentview = nullptr;  // U8 [S, S, 3], S = config.image_size
  const std::uint8_t* wrist = nullptr;      // U8 [S, S, 3]
  int image_size = 64;
  std::array<float, 8> proprio{};  // raw; normalised with the config's mean / std
  std::string instruction;
};

/// What one query computes.
struct QueryConfig {
  Head head = Head::flow;
  int K = 5;             // perturbed chunks (and sampled chunks); 0: the nominal alone
  float sigma = 0.25f;   // std of the activation noise
  int site_begin = 0;    // perturbed layers: [site_begin, site_end) of the backbone
  int site_end = -1;     // -1: through the last layer
  bool sampling = true;  // also compute K sampled chunks (flow head only)
  // Flow head: std of the start noise x0 shared by the nominal and the K perturbed
  // chunks. 1 is the prior the head was trained from; below 1 the executed chunk moves
  // toward the middle of the flow's action distribution (0: deterministic).
  float start_noise_scale = 1.0f;
  // Flow head: std of the K sampled chunks' start noises. 1 measures the spread of the
  // flow as trained; start_noise_scale measures it at the scale the robot acts from (the
  // two readings of the paper's sampling baseline). Either way the executed chunk, and so
  // the rollout, is the same.
  float sampled_start_noise_scale = 1.0f;
};

/// The flow start-noise scale Qualm's tools and services run the flow head with
/// (QueryConfig::start_noise_scale). On the calibration seeds 0.5 lifted flow-kp from
/// 84 / 59 % to 92 / 81 % on goal / long (docs/model.md, "Start noise").
inline constexpr float kDeployedStartNoise = 0.5f;

/// Named intermediate tensors, as llama.cpp's cb(cur, name, il): "inp_embd",
/// "backbone.mlp.hidden" (GELU output before fc2, unperturbed: the noise enters as the
/// precomputed W2·eps after fc2), "backbone.out" (per layer), "backbone.norm",
/// "head.out" (per Euler step for the flow head, layer = step). Rows cover all 1 + K
/// sequences (row block k·T.. belongs to perturbed sample k, block 0 to the nominal).
using Observer =
    std::function<void(const char* name, int layer, const float* data, int rows, int cols)>;

struct QueryResult {
  std::vector<float> nominal;    // F32 [H, d]
  std::vector<float> perturbed;  // F32 [K, H, d]
  std::vector<float> sampled;    // F32 [K, H, d]; empty for the L1 head or sampling off
  int K = 0, H = 0, d = 0;
};

class BatchWorkspace;

/// One episode's state. Not thread-safe; use one per robot. It holds a packed copy of the
/// weights' linear layers (model/gemm.hpp), about the weights' size, made at construction:
/// the Weights must not change while a state made from them lives.
///
/// Randomness, from three streams derived from the episode seed, so the executed nominal
/// chunk depends on the seed alone (not on K, sigma, the perturbed layers or sampling):
///  - at reset, the eps stream: eps[k, l] ~ N(0, sigma²), F32 [T, F] for k < K and
///    perturbed layers l, drawn once and reused every step; W2·eps [T, D] precomputed;
///  - per query (flow head), the start stream: one start noise x0 [H, d] shared by the
///    nominal and all K perturbed chunks; the sampled stream: K start noises for the
///    sampled chunks. All are drawn from N(0, I), then x0 is multiplied by
///    start_noise_scale and the sampled ones by sampled_start_noise_scale, so no stream
///    depends on either.
/// The same seed and the same sequence of queries give the same outputs, bit for bit
/// (for a fixed OpenMP thread count).
class InferenceState {
 public:
  /// Throws std::invalid_argument for a bad QueryConfig (K < 1, sigma < 0, bad range,
  /// a head the weights do not have).
  InferenceState(const Weights& weights, const QueryConfig& config, std::uint64_t episode_seed);
  ~InferenceState();
  InferenceState(InferenceState&&) noexcept;
  InferenceState& operator=(InferenceState&&) noexcept;

  /// Starts a new episode: reseeds and redraws the perturbation noise.
  void reset(std::uint64_t episode_seed);
  const QueryConfig& config() const;
  int step() const;  // queries since reset
  /// eps[k, layer], F32 [T, F]; nullptr when `layer` is not perturbed.
  const float* site_noise(int k, int layer) const;
  /// Test hook: add eps to the MLP hidden before fc2 instead of the precomputed W2·eps
  /// (the two agree to float rounding).
  void set_direct_perturbation(bool direct);
  /// Test hook: run the backbone one sequence at a time and the head one chunk at a time
  /// (the reference for the batched path; equal to float rounding).
  void set_unbatched(bool unbatched);

  struct Impl;

 private:
  friend void query(const Weights&, InferenceState&, const Observation&, QueryResult&,
                    const Observer&);
  friend void query_batch(const Weights&, BatchWorkspace&, std::span<InferenceState* const>,
                          std::span<const Observation>, std::span<QueryResult>);
  std::unique_ptr<Impl> impl_;
};

/// One uncertainty query: nominal, K perturbed and (flow) K sampled chunks, batched. With
/// two or more model threads (threads()) the batch runs as two halves side by side, the
/// backbone's sequences and then the head's chunks (the backbone whole when an observer is
/// given); the outputs equal one thread's to float rounding. Throws std::invalid_argument when the
/// observation's images have the wrong size or the state was made for other weights.
void query(const Weights& weights, InferenceState& state, const Observation& obs, QueryResult& out,
           const Observer& observer = {});

/// Scratch for query_batch: the activation buffers of several robots' queries run as one
/// (backbone sequences and head chunks of all of them), allocated at the first batch and
/// again only when a batch needs more robots or another shape. Not thread-safe; one per
/// thread that calls query_batch.
class BatchWorkspace {
 public:
  BatchWorkspace();
  ~BatchWorkspace();
  BatchWorkspace(BatchWorkspace&&) noexcept;
  BatchWorkspace& operator=(BatchWorkspace&&) noexcept;
  /// Robots the buffers hold now (0 before the first batch of two or more).
  int capacity() const;

  struct Impl;

 private:
  friend void query_batch(const Weights&, BatchWorkspace&, std::span<InferenceState* const>,
                          std::span<const Observation>, std::span<QueryResult>);
  std::unique_ptr<Impl> impl_;
};

/// Whether queries of states made with `a` and `b` can share one query_batch: the same
/// head, K, perturbed layers and sampling. Sigma and the start-noise scales may differ:
/// they act through each state's own draws.
bool batchable(const QueryConfig& a, const QueryConfig& b);

/// Several robots' uncertainty queries as one forward pass: the backbone over all their
/// 1 + K sequences together (each observation embedded once, its layers below the first
/// perturbed one run once), the head over all their chunks together, in two halves side by
/// side on two or more threads (as query()). out[i] equals what query(weights,
/// *states[i], obs[i], out[i]) would give to float rounding (1e-5), and each state
/// advances exactly as that query would (its own noise and random streams), so a robot's
/// outputs do not depend on the others in its batch beyond rounding. One state (or a state
/// with set_unbatched) runs query() itself. No observer. Throws std::invalid_argument
/// before any state changes when the three spans' sizes differ, a state is null, appears
/// twice or was made for other weights, two states are not batchable, or an observation's
/// images have the wrong size.
void query_batch(const Weights& weights, BatchWorkspace& workspace,
                 std::span<InferenceState* const> states, std::span<const Observation> obs,
                 std::span<QueryResult> out);

/// The waypoint head's target for a TCP-relative waypoint o (metres): o / (|o| + 5 cm),
/// linear (×20) within a few centimetres and bounded (|y| < 1) further out.
std::array<float, 3> squash_waypoint(const std::array<float, 3>& o);
/// Inverse of squash_waypoint (for |y| < 1): metres.
std::array<float, 3> unsquash_waypoint(const std::array<float, 3>& y);

/// The auxiliary waypoint head (config.waypoint_head) on one sequence of "backbone.norm"
/// (F32 [T, D], e.g. the nominal block an Observer sees): where the model thinks the
/// expert would drive the TCP, metres relative to the TCP (unsquash_waypoint applied).
/// A diagnostic (`qualm sim --trace`); queries do not compute it.
std::array<float, 3> waypoint_from_memory(const Weights& weights, const float* sequence);

/// Floating-point operations of one query (for GFLOP/s figures), counting multiply-adds
/// as two.
double query_flops(const ModelConfig& config, const QueryConfig& q);

/// Floating-point operations of one training step on `batch` samples, forward and
/// backward, as 3 × the forward (each product's backward is two products of its size):
/// the backbone once per sample and one pass of each head the config has (the flow head
/// at one flow time). For GFLOP/s figures and the bound a training step's speed-up over
/// a peer can reach (docs/model.md).
double train_step_flops(const ModelConfig& config, int batch);

// ---- training graph ------------------------------------------------------------------

/// A training batch of B samples. T is float for training, double for gradient checks.
template <class T>
struct Batch {
  int B = 0;
  AlignedVector<T> patches;           // [B, cameras·P, patch_dim] (see patchify)
  AlignedVector<std::int32_t> words;  // [B, max_words]
  AlignedVector<T> proprio;           // [B, 8], normalised
  AlignedVector<T> actions;           // [B, H, d] target chunk
  AlignedVector<T> noise;             // [B, H, d] flow start noise x0
  AlignedVector<T> time;              // [B] flow time t in [0, 1]
  AlignedVector<T> waypoint;          // [B, 3] waypoint target; empty = no waypoint loss
};

struct Losses {
  double flow = 0;      // mean squared velocity error
  double l1 = 0;        // mean absolute chunk error
  double waypoint = 0;  // mean squared waypoint error (waypoint head and targets present)
  double total = 0;     // flow + l1 + waypoint_weight · waypoint (what is minimised)
  double action() const { return flow + l1; }
};

/// Forward and backward over a batch: the training graph with its activation buffers,
/// sized for up to `max_batch` samples. Not thread-safe.
template <class T>
class Graph {
 public:
  Graph(const ModelConfig& config, const std::vector<TensorInfo>& layout, int max_batch);
  ~Graph();
  /// Losses of `batch` under `params` [n_params]; if `grads` [n_params] is given, ADDS the
  /// gradient of `total` to it.
  Losses run(const T* params, T* grads, const Batch<T>& batch);
  /// Weight of the waypoint loss in `total` (default 1).
  void set_waypoint_weight(double weight);
  /// Head outputs of the last run(), F32 [B, H, d] (flow: velocity, l1: chunk).
  const T* flow_output() const;
  const T* l1_output() const;

 private:
  struct Impl;
  std::unique_ptr<Impl> impl_;
};

/// Sinusoidal features of the flow time t: [sin(t·f_i), cos(t·f_i)], f_i geometric from
/// 1 to 1000, out [time_dim].
template <class T>
void time_features(T* out, T t, int time_dim);

}  // namespace qualm::model
