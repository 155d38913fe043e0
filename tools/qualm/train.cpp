// `qualm train`: behaviour cloning of the reference VLA on a `qualm dataset` file.
// Trains the flow and L1 heads jointly on one backbone (model/trainer.hpp) and writes
// the `flow` and `l1` variants as separate weights files.
#if defined(QUALM_HAVE_MODEL)

#include "demos/dataset.hpp"
#include "model/layers.hpp"
#include "model/trainer.hpp"
#include "model/weights.hpp"
#include "tools/qualm/verbs.hpp"

#include <algorithm>
#include <cstdio>
#include <filesystem>
#include <sstream>

namespace qualm::tools {
namespace {

struct TrainOptions {
  std::string dataset = "data/demos.qds";
  std::string flow_out = "models/flow.qvla";
  std::string l1_out = "models/l1.qvla";
  std::vector<std::string> heads{"flow", "l1"};
  model::ModelConfig model;
  model::TrainConfig train;
  int threads = 0;
  int max_demos = -1;
  bool quiet = false;
};

void run_train(const TrainOptions& o) {
  model::ModelConfig mc = o.model;
  mc.flow_head = std::find(o.heads.begin(), o.heads.end(), "flow") != o.heads.end();
  mc.l1_head = std::find(o.heads.begin(), o.heads.end(), "l1") != o.heads.end();
  if (!mc.flow_head && !mc.l1_head) throw UsageError("--heads must name flow, l1 or both");
  try {
    mc.validate();
  } catch (const std::exception& e) {
    throw UsageError(e.what());
  }
  if (o.train.waypoint_weight < 0) throw UsageError("--waypoint-loss must be >= 0");
  mc.waypoint_head = o.train.waypoint_weight > 0;
  if (o.threads > 0) model::set_threads(o.threads);

  std::fprintf(stderr, "qualm train: reading %s\n", o.dataset.c_str());
  std::vector<demos::Demo> demos;
  try {
    demos = demos::read_dataset(o.dataset);
  } catch (const std::exception& e) {
    throw UsageError(e.what());
  }
  if (o.max_demos >= 0 && int(demos.size()) > o.max_demos) demos.resize(o.max_demos);
  std::size_t steps = 0;
  for (const auto& d : demos) steps += d.steps.size();
  if (demos.empty()) throw UsageError("dataset '" + o.dataset + "' holds no demos");
  mc.image_size = demos.front().image_width;
  std::fprintf(stderr,
               "qualm train: %zu demos, %zu samples, images %dx%d; patch %d, keypoints %d, width "
               "%d, %d layers, batch %d, %d steps, %d thread(s), %d shard(s)\n",
               demos.size(), steps, mc.image_size, mc.image_size, mc.patch, mc.keypoints, mc.width,
               mc.layers, o.train.batch, o.train.steps, model::threads(), o.train.shards);

  model::TrainConfig tc = o.train;
  if (!o.quiet)
    tc.log = [](const std::string& line) {
      std::fprintf(stderr, "qualm train: %s\n", line.c_str());
    };
  model::TrainResult r;
  try {
    r = model::train(demos, mc, tc);
  } catch (const std::exception& e) {
    throw UsageError(e.what());
  }

  std::ostringstream cmd;
  cmd << "qualm train --dataset " << o.dataset << " --steps " << tc.steps << " --batch " << tc.batch
      << " --lr " << tc.lr << " --warmup " << tc.warmup << " --patch " << mc.patch << " --width "
      << mc.width << " --layers " << mc.layers << " --seed " << tc.seed;
  if (mc.keypoints > 0)
    cmd << " --keypoints " << mc.keypoints << " --stem-channels " << mc.stem_channels;
  if (mc.waypoint_head) cmd << " --waypoint-loss " << tc.waypoint_weight;
  if (tc.shards > 1) cmd << " --shards " << tc.shards;
  if (!tc.init.empty()) cmd << " --init " << tc.init;
  nlohmann::json meta = {{"dataset", o.dataset},
                         {"demos", demos.size()},
                         {"samples", steps},
                         {"steps", tc.steps},
                         {"batch", tc.batch},
                         {"seed", tc.seed},
                         {"threads", model::threads()},
                         {"shards", tc.shards},
                         {"train_seconds", r.seconds},
                         {"samples_per_s", r.samples_per_s},
                         {"val_loss", r.val_loss},
                         {"final_train_loss", r.history.empty() ? -1.0 : r.history.back().total},
                         {"command", cmd.str()}};
  auto write = [&](const std::string& path, bool flow, bool l1) {
    if (path.empty()) return;
    std::filesystem::path p(path);
    if (p.has_parent_path()) std::filesystem::create_directories(p.parent_path());
    const auto w = r.weights.with_heads(flow, l1);
    auto m = meta;
    m["head"] = flow ? "flow" : "l1";
    w.save(path, m);
    std::fprintf(stderr, "qualm train: wrote %s (%lld parameters, %.1f MiB)\n", path.c_str(),
                 static_cast<long long>(w.parameter_count()),
                 double(std::filesystem::file_size(path)) / (1 << 20));
  };
  if (mc.flow_head) write(o.flow_out, true, false);
  if (mc.l1_head) write(o.l1_out, false, true);
  if (mc.flow_head && o.flow_out.empty())
    std::fprintf(stderr, "qualm train: the flow variant is not written (no --flow-out)\n");
  if (mc.l1_head && o.l1_out.empty())
    std::fprintf(stderr, "qualm train: the L1 variant is not written (no --l1-out)\n");
  std::fprintf(stderr, "qualm train: %.0f s, %.1f samples/s, validation loss %.4f\n", r.seconds,
               r.samples_per_s, r.val_loss);
}

void add_train(CLI::App& app) {
  auto o = std::make_shared<TrainOptions>();
  o->model.patch = 16;           // the shipped models' patch size (docs/model.md: time budget)
  o->train.waypoint_weight = 0;  // off unless asked for: older datasets have no waypoints
  app.add_option("--dataset", o->dataset, "dataset file from `qualm dataset`")
      ->capture_default_str();
  auto* flow_out = app.add_option("--flow-out", o->flow_out,
                                  "weights of the flow variant ('' = skip; naming only "
                                  "--l1-out skips it too)")
                       ->capture_default_str();
  auto* l1_out = app.add_option("--l1-out", o->l1_out,
                                "weights of the L1 variant ('' = skip; naming only --flow-out "
                                "skips it too)")
                     ->capture_default_str();
  app.add_option("--heads", o->heads, "heads to train: flow,l1 | flow | l1")
      ->delimiter(',')
      ->check(CLI::IsMember({"flow", "l1"}))
      ->capture_default_str();
  app.add_option("--steps", o->train.steps, "optimizer steps")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--batch", o->train.batch, "batch size")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--lr", o->train.lr, "peak learning rate")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--warmup", o->train.warmup, "warm-up steps")->capture_default_str();
  app.add_option("--weight-decay", o->train.weight_decay, "AdamW weight decay")
      ->capture_default_str();
  app.add_option("--clip", o->train.clip, "gradient norm clip")->capture_default_str();
  app.add_option("--seed", o->train.seed, "seed (init, split, shuffling, noise)")
      ->capture_default_str();
  app.add_option("--val-demos", o->train.val_demos, "held-out demos for the validation loss")
      ->capture_default_str();
  app.add_option("--val-every", o->train.val_every, "steps between validation losses")
      ->capture_default_str();
  app.add_flag("-q,--quiet", o->quiet, "no progress lines");
  app.add_option("--log-every", o->train.log_every, "steps between progress lines")
      ->capture_default_str();
  app.add_option("--checkpoint", o->train.checkpoint,
                 "checkpoint path (optimizer state at PATH.opt)");
  app.add_option("--checkpoint-every", o->train.checkpoint_every, "steps between checkpoints")
      ->capture_default_str();
  app.add_flag("--resume", o->train.resume, "continue from --checkpoint");
  app.add_option("--init", o->train.init,
                 "start from this weights file (fine-tuning: fresh optimizer and schedule; the "
                 "file's input normalisation is kept)")
      ->check(CLI::ExistingFile);
  app.add_option("--stop-after", o->train.stop_after,
                 "stop after N steps of this run (keeps the schedule)");
  app.add_option("--waypoint-loss", o->train.waypoint_weight,
                 "weight of the auxiliary loss on the expert's waypoint (0 = off; needs a "
                 "dataset with waypoints; docs/model.md)")
      ->capture_default_str();
  app.add_option("--patch", o->model.patch, "patch size (8 or 16)")->capture_default_str();
  app.add_option("--keypoints", o->model.keypoints,
                 "spatial-softmax keypoints per camera from a small conv stem, one extra token "
                 "per camera (0 = no stem; docs/model.md)")
      ->capture_default_str()
      ->check(CLI::Range(0, model::kMaxKeypoints));
  app.add_option("--stem-channels", o->model.stem_channels, "channels of the stem's first conv")
      ->capture_default_str()
      ->check(CLI::Range(1, 256));
  app.add_option("--width", o->model.width, "model width")->capture_default_str();
  app.add_option("--layers", o->model.layers, "backbone layers")->capture_default_str();
  app.add_option("--heads-per-layer", o->model.heads, "attention heads")->capture_default_str();
  app.add_option("--mlp", o->model.mlp, "backbone MLP hidden size")->capture_default_str();
  app.add_option("--head-layers", o->model.head_layers, "blocks per action head")
      ->capture_default_str();
  app.add_option("--max-words", o->model.max_words, "instruction tokens")->capture_default_str();
  app.add_option("--threads", o->threads, "model threads (default: QUALM_MODEL_THREADS or 1)");
  app.add_option("--shards", o->train.shards,
                 "data parallelism: split each batch over this many threads, one part each "
                 "(faster than --threads alone on 2 cores; weights depend on it)")
      ->capture_default_str()
      ->check(CLI::PositiveNumber);
  app.add_option("--max-demos", o->max_demos, "use only the first N demos (quick runs)");
  app.callback([o, flow_out, l1_out] {
    // A run that names one output must not overwrite the other head's shipped default.
    if (flow_out->count() > 0 && l1_out->count() == 0) o->l1_out.clear();
    if (l1_out->count() > 0 && flow_out->count() == 0) o->flow_out.clear();
    run_train(*o);
  });
}

VerbRegistrar reg{"train", "Train the reference VLA (flow and L1 heads) on expert demos",
                  add_train};

}  // namespace
}  // namespace qualm::tools

#endif  // QUALM_HAVE_MODEL
