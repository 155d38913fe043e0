// The reference VLA's graph: backbone and heads, forward and backward, and the batched
// uncertainty query. See vla.hpp for the architecture and the randomness contract.
#include "model/eigen.hpp"
//
#include "model/vla.hpp"

#include "model/gemm.hpp"
#include "model/layers.hpp"
#include "model/rng.hpp"

#include <algorithm>
#include <cmath>
#include <cstring>
#include <map>
#include <stdexcept>
#include <unordered_map>

namespace qualm::model {

Head parse_head(const std::string& name) {
  if (name == "flow") return Head::flow;
  if (name == "l1") return Head::l1;
  throw std::invalid_argument("unknown head '" + name + "' (expected flow or l1)");
}
const char* head_name(Head h) { return h == Head::flow ? "flow" : "l1"; }

template <class T>
void time_features(T* out, T t, int time_dim) {
  const int half = time_dim / 2;
  for (int i = 0; i < half; ++i) {
    const double f = std::exp(std::log(1000.0) * (half > 1 ? double(i) / (half - 1) : 0.0));
    out[i] = T(std::sin(double(t) * f));
    out[half + i] = T(std::cos(double(t) * f));
  }
}
template void time_features<float>(float*, float, int);
template void time_features<double>(double*, double, int);

namespace {

using detail::CMapR;
using detail::MapR;

// ---- parameter index: offsets of every tensor, resolved once by name ----------------------
struct Lin {
  std::int64_t w = -1, b = -1;
};
struct Ln {
  std::int64_t g = -1, b = -1;
};
struct BBlock {
  Ln ln1;
  Lin qkv, proj;
  Ln ln2;
  Lin fc1, fc2;
};
struct HBlock {
  Ln ln1;
  Lin sa_qkv, sa_proj;
  Ln ln2;
  Lin ca_q, ca_kv, ca_proj;
  Ln ln3;
  Lin fc1, fc2;
};
struct HeadIx {
  bool present = false, flow = false;
  Lin action_in, time;       // flow only
  std::int64_t tokens = -1;  // flow.pos or l1.queries [H, D]
  std::vector<HBlock> blocks;
  Ln ln_f;
  Lin out;
};
struct Index {
  Lin patch, proprio;
  Lin conv1, conv2;           // keypoint stem (config.keypoints > 0)
  std::vector<Lin> kp_token;  // per camera
  std::int64_t word = -1, pos = -1;
  std::vector<BBlock> blocks;
  Ln ln_f;
  HeadIx flow, l1;
  Lin waypoint;  // auxiliary, training only
};

// The keypoint stem's two convolutions over `images` camera images (kStemConv1/2).
ConvShape stem_conv1(const ModelConfig& c, int images) {
  const auto [k, st, pad] = kStemConv1;
  return {images, c.image_size, c.image_size, 3, c.stem_channels, k, st, pad};
}
ConvShape stem_conv2(const ModelConfig& c, int images) {
  const ConvShape s1 = stem_conv1(c, images);
  const auto [k, st, pad] = kStemConv2;
  return {images, s1.Ho(), s1.Wo(), c.stem_channels, c.keypoints, k, st, pad};
}

Index build_index(const ModelConfig& c, const std::vector<TensorInfo>& layout) {
  std::map<std::string, std::int64_t> off;
  for (const auto& t : layout) off[t.name] = t.offset;
  auto at = [&](const std::string& n) {
    auto it = off.find(n);
    if (it == off.end()) throw std::runtime_error("parameter layout lacks tensor '" + n + "'");
    return it->second;
  };
  auto lin = [&](const std::string& p) { return Lin{at(p + ".w"), at(p + ".b")}; };
  auto ln = [&](const std::string& p) { return Ln{at(p + ".g"), at(p + ".b")}; };
  Index ix;
  ix.patch = lin("patch");
  if (c.keypoints > 0) {
    ix.conv1 = lin("stem.conv1");
    ix.conv2 = lin("stem.conv2");
    for (int cam = 0; cam < c.cameras; ++cam)
      ix.kp_token.push_back(lin("stem.token." + std::to_string(cam)));
  }
  ix.proprio = lin("proprio");
  ix.word = at("word.emb");
  ix.pos = at("pos");
  for (int l = 0; l < c.layers; ++l) {
    const std::string p = "backbone." + std::to_string(l);
    ix.blocks.push_back({ln(p + ".ln1"), lin(p + ".attn.qkv"), lin(p + ".attn.proj"),
                         ln(p + ".ln2"), lin(p + ".mlp.fc1"), lin(p + ".mlp.fc2")});
  }
  ix.ln_f = ln("backbone.ln_f");
  auto head = [&](const std::string& h, bool flow) {
    HeadIx hx;
    hx.present = true;
    hx.flow = flow;
    if (flow) {
      hx.action_in = lin(h + ".action_in");
      hx.time = lin(h + ".time");
      hx.tokens = at(h + ".pos");
    } else {
      hx.tokens = at(h + ".queries");
    }
    for (int j = 0; j < c.head_layers; ++j) {
      const std::string p = h + "." + std::to_string(j);
      hx.blocks.push_back({ln(p + ".ln1"), lin(p + ".sa.qkv"), lin(p + ".sa.proj"), ln(p + ".ln2"),
                           lin(p + ".ca.q"), lin(p + ".ca.kv"), lin(p + ".ca.proj"), ln(p + ".ln3"),
                           lin(p + ".mlp.fc1"), lin(p + ".mlp.fc2")});
    }
    hx.ln_f = ln(h + ".ln_f");
    hx.out = lin(h + ".out");
    return hx;
  };
  if (c.flow_head) ix.flow = head("flow", true);
  if (c.l1_head) ix.l1 = head("l1", false);
  if (c.waypoint_head) ix.waypoint = lin("waypoint");
  return ix;
}

template <class T>
using V = AlignedVector<T>;

// Inference copies of the linear layers' weights (every 2-D "*.w" tensor whose width
// gemm_packed takes), packed once, by offset of W in the parameter buffer.
class Packs {
 public:
  Packs(const std::vector<TensorInfo>& layout, const float* P) {
    for (const auto& t : layout) {
      const bool linear = t.name.size() > 2 && t.name.compare(t.name.size() - 2, 2, ".w") == 0;
      if (!linear || t.shape.size() != 2 || t.shape[1] % PackedWeight::panel_width()) continue;
      by_offset_.emplace(t.offset, PackedWeight(P + t.offset, t.shape[0], t.shape[1]));
    }
  }
  const PackedWeight* find(std::int64_t w) const {
    const auto it = by_offset_.find(w);
    return it == by_offset_.end() ? nullptr : &it->second;
  }

 private:
  std::unordered_map<std::int64_t, PackedWeight> by_offset_;
};

template <class T>
void zero(V<T>& v, std::size_t n) {
  std::memset(v.data(), 0, sizeof(T) * n);
}
template <class T>
void add_to(T* dst, const T* src, std::int64_t n) {
  Eigen::Map<Eigen::Array<T, Eigen::Dynamic, 1>>(dst, n) +=
      Eigen::Map<const Eigen::Array<T, Eigen::Dynamic, 1>>(src, n);
}

// Perturbation of the backbone, per sequence: sample[b] is the perturbation sample k of
// sequence b, or -1 for an unperturbed sequence.
struct Perturb {
  const int* sample = nullptr;
  int l0 = 0, l1 = 0;            // perturbed layers [l0, l1)
  const float* eps = nullptr;    // [K, l1-l0, T, F]
  const float* w2eps = nullptr;  // [K, l1-l0, T, D]
  bool direct = false;
  // Per sequence b, the eps / w2eps of its own robot's state (query_batch: every robot
  // has its own noise); null: eps / w2eps above for every sequence.
  const float* const* eps_of = nullptr;
  const float* const* w2eps_of = nullptr;
  const float* eps_at(int b) const { return eps_of ? eps_of[b] : eps; }
  const float* w2eps_at(int b) const { return w2eps_of ? w2eps_of[b] : w2eps; }
};

template <class T>
struct BlockActs {
  V<T> ln1, ln1_m, ln1_r, qkv, att, ao, x1, ln2, ln2_m, ln2_r, h, g, out;
};

template <class T>
struct HBlockActs {
  V<T> ln1, ln1_m, ln1_r, qkv, att, ao, z1, ln2, ln2_m, ln2_r, q, kv, catt, cao, z2, ln3, ln3_m,
      ln3_r, h, g, out;
};

template <class T>
struct HeadWs {
  V<T> tfeat, tpre, temb, z0;
  std::vector<HBlockActs<T>> blocks;
  V<T> zf, zf_m, zf_r, out;
  // backward
  V<T> dz, dz1, dln, dao, dqkv, dq, dkv, dhid, dtemb, dtpre;
};

// The network and its activation buffers for up to maxB backbone sequences and maxBh
// chunks per head. All buffers are allocated here, none in forward passes.
template <class T>
struct Net {
  const ModelConfig c;
  Index ix;
  int maxB, maxBh, maxBm;
  bool train;
  int D, Tn, CP, Lw, F, NH, H, d, Fh, Dt, pd;
  int KT;  // keypoint tokens per sequence (0 without the stem)

  V<T> patch_out, word_out, prop_out, x0;
  // Keypoint stem, over maxB·cameras images: image [S, S, 3] → conv1 (col1, h1, g1) →
  // conv2 (col2, z2), both at S/4 → spatial softmax (prob) → kp [2·keypoints] → kp_out [D].
  V<T> img, col1, h1, g1, col2, z2, prob, kp, kp_out;
  V<T> dkp_out, dkp, dz2, dcol2, dg1, dh1;
  std::vector<BlockActs<T>> blocks;
  V<T> mem, mem_m, mem_r;
  V<T> dmem, dx, dx1, dln, dao, dqkv, dhid, dgather;
  HeadWs<T> flow_ws, l1_ws;
  const Observer* cb = nullptr;
  const Packs* packs = nullptr;  // inference: packed weights (float only); null in training

  // out[N, O] = in[N, I] · W + b for the linear layer l: packed when the weights are.
  void lin(T* out, const T* in, const T* P, const Lin& l, int N, int I, int O) const {
    if constexpr (std::is_same_v<T, float>) {
      if (const PackedWeight* w = packs ? packs->find(l.w) : nullptr) {
        gemm_packed(out, in, *w, P + l.b, N);
        return;
      }
    }
    linear_forward(out, in, P + l.w, P + l.b, N, I, O);
  }

  Net(const ModelConfig& cfg, const std::vector<TensorInfo>& layout, int max_b, int max_bh,
      int max_bm, bool training)
      : c(cfg),
        ix(build_index(cfg, layout)),
        maxB(max_b),
        maxBh(max_bh),
        maxBm(max_bm),
        train(training) {
    D = c.width, Tn = c.tokens(), CP = c.cameras * c.patches_per_camera(), Lw = c.max_words;
    F = c.mlp, NH = c.heads, H = c.horizon, d = c.action_dim, Fh = c.head_mlp, Dt = c.time_dim;
    pd = c.patch_dim();
    KT = c.keypoint_tokens();
    const std::size_t N = std::size_t(maxB) * Tn;
    if (c.keypoints > 0) alloc_stem();
    patch_out.resize(std::size_t(maxB) * CP * D);
    word_out.resize(std::size_t(maxB) * Lw * D);
    prop_out.resize(std::size_t(maxB) * D);
    x0.resize(N * D);
    blocks.resize(c.layers);
    for (auto& a : blocks) {
      for (V<T>* v : {&a.ln1, &a.ao, &a.x1, &a.ln2, &a.out}) v->resize(N * D);
      for (V<T>* v : {&a.ln1_m, &a.ln1_r, &a.ln2_m, &a.ln2_r}) v->resize(N);
      a.qkv.resize(N * 3 * D);
      a.att.resize(std::size_t(maxB) * NH * Tn * Tn);
      a.h.resize(N * F);
      a.g.resize(N * F);
    }
    mem.resize(N * D);
    mem_m.resize(N);
    mem_r.resize(N);
    if (train) {
      for (V<T>* v : {&dmem, &dx, &dx1, &dln, &dao, &dgather}) v->resize(N * D);
      dqkv.resize(N * 3 * D);
      dhid.resize(N * F);
    }
    if (c.flow_head) alloc_head(flow_ws, true);
    if (c.l1_head) alloc_head(l1_ws, false);
  }

  void alloc_stem() {
    const int NI = maxB * c.cameras;
    const ConvShape s1 = stem_conv1(c, NI), s2 = stem_conv2(c, NI);
    img.resize(std::size_t(NI) * c.image_size * c.image_size * 3);
    col1.resize(std::size_t(s1.rows()) * s1.patch());
    for (V<T>* v : {&h1, &g1}) v->resize(std::size_t(s1.rows()) * s1.Cout);
    col2.resize(std::size_t(s2.rows()) * s2.patch());
    for (V<T>* v : {&z2, &prob}) v->resize(std::size_t(s2.rows()) * s2.Cout);
    kp.resize(std::size_t(NI) * 2 * c.keypoints);
    kp_out.resize(std::size_t(NI) * D);
    if (train) {
      dkp_out.resize(kp_out.size());
      dkp.resize(kp.size());
      dz2.resize(z2.size());
      dcol2.resize(col2.size());
      dg1.resize(g1.size());
      dh1.resize(h1.size());
    }
  }

  // The keypoint stem over B samples' camera images, read back from their patches
  // (patchify's layout), so the batch and query inputs stay one patch buffer.
  // Output: kp_out [B·cameras, D], row b·cameras + cam.
  void stem_forward(const T* P, int B, const T* patches) {
    const int S = c.image_size, p = c.patch, pw = S / p, NI = B * c.cameras;
    for (int i = 0; i < NI; ++i) {
      const T* src = patches + std::size_t(i) * c.patches_per_camera() * pd;
      T* dst = img.data() + std::size_t(i) * S * S * 3;
      for (int y = 0; y < S; ++y)
        for (int x = 0; x < S; ++x)
          std::memcpy(dst + (std::size_t(y) * S + x) * 3,
                      src + std::size_t((y / p) * pw + x / p) * pd + ((y % p) * p + x % p) * 3,
                      sizeof(T) * 3);
    }
    const ConvShape s1 = stem_conv1(c, NI), s2 = stem_conv2(c, NI);
    conv2d_forward(h1.data(), col1.data(), img.data(), P + ix.conv1.w, P + ix.conv1.b, s1);
    gelu_forward(g1.data(), h1.data(), std::int64_t(s1.rows()) * s1.Cout);
    conv2d_forward(z2.data(), col2.data(), g1.data(), P + ix.conv2.w, P + ix.conv2.b, s2);
    spatial_softmax_forward(kp.data(), prob.data(), z2.data(), NI, s2.Ho(), s2.Wo(), c.keypoints);
    const int K2 = 2 * c.keypoints;
    for (int i = 0; i < NI; ++i) {
      const Lin& w = ix.kp_token[i % c.cameras];
      lin(kp_out.data() + std::size_t(i) * D, kp.data() + std::size_t(i) * K2, P, w, 1, K2, D);
    }
  }

  // Backward of stem_forward given dkp_out [B·cameras, D].
  void stem_backward(const T* P, T* G, int B) {
    const int NI = B * c.cameras, K2 = 2 * c.keypoints;
    const ConvShape s1 = stem_conv1(c, NI), s2 = stem_conv2(c, NI);
    zero(dkp, std::size_t(NI) * K2);
    for (int i = 0; i < NI; ++i) {
      const Lin& w = ix.kp_token[i % c.cameras];
      linear_backward(dkp.data() + std::size_t(i) * K2, G + w.w, G + w.b,
                      dkp_out.data() + std::size_t(i) * D, kp.data() + std::size_t(i) * K2, P + w.w,
                      1, K2, D);
    }
    zero(dz2, std::size_t(s2.rows()) * s2.Cout);
    spatial_softmax_backward(dz2.data(), dkp.data(), prob.data(), NI, s2.Ho(), s2.Wo(),
                             c.keypoints);
    zero(dg1, std::size_t(s1.rows()) * s1.Cout);
    conv2d_backward(dg1.data(), G + ix.conv2.w, G + ix.conv2.b, dcol2.data(), dz2.data(),
                    col2.data(), P + ix.conv2.w, s2);
    zero(dh1, std::size_t(s1.rows()) * s1.Cout);
    gelu_backward(dh1.data(), h1.data(), dg1.data(), std::int64_t(s1.rows()) * s1.Cout);
    conv2d_backward<T>(nullptr, G + ix.conv1.w, G + ix.conv1.b, nullptr, dh1.data(), col1.data(),
                       P + ix.conv1.w, s1);
  }

  void alloc_head(HeadWs<T>& w, bool flow) {
    const std::size_t Nh = std::size_t(maxBh) * H, Nm = std::size_t(maxBm) * Tn;
    if (flow) {
      w.tfeat.resize(std::size_t(maxBh) * Dt);
      w.tpre.resize(std::size_t(maxBh) * D);
      w.temb.resize(std::size_t(maxBh) * D);
    }
    w.z0.resize(Nh * D);
    w.blocks.resize(c.head_layers);
    for (auto& a : w.blocks) {
      for (V<T>* v : {&a.ln1, &a.ao, &a.z1, &a.ln2, &a.q, &a.cao, &a.z2, &a.ln3, &a.out})
        v->resize(Nh * D);
      for (V<T>* v : {&a.ln1_m, &a.ln1_r, &a.ln2_m, &a.ln2_r, &a.ln3_m, &a.ln3_r}) v->resize(Nh);
      a.qkv.resize(Nh * 3 * D);
      a.att.resize(std::size_t(maxBh) * NH * H * H);
      a.kv.resize(Nm * 2 * D);
      a.catt.resize(std::size_t(maxBh) * NH * H * Tn);
      a.h.resize(Nh * Fh);
      a.g.resize(Nh * Fh);
    }
    w.zf.resize(Nh * D);
    w.zf_m.resize(Nh);
    w.zf_r.resize(Nh);
    w.out.resize(Nh * d);
    if (train) {
      for (V<T>* v : {&w.dz, &w.dz1, &w.dln, &w.dao, &w.dq}) v->resize(Nh * D);
      w.dqkv.resize(Nh * 3 * D);
      w.dkv.resize(Nm * 2 * D);
      w.dhid.resize(Nh * Fh);
      w.dtemb.resize(std::size_t(maxBh) * D);
      w.dtpre.resize(std::size_t(maxBh) * D);
    }
  }

  void observe(const char* name, int layer, const T* data, int rows, int cols) const {
    if constexpr (std::is_same_v<T, float>) {
      if (cb && *cb) (*cb)(name, layer, data, rows, cols);
    }
  }

  // Embeds B observations into x0 [B·Tn, D].
  void embed(const T* P, int B, const T* patches, const std::int32_t* words, const T* proprio) {
    lin(patch_out.data(), patches, P, ix.patch, B * CP, pd, D);  // patch_embed_forward
    embedding_forward(word_out.data(), words, P + ix.word, B * Lw, D);
    lin(prop_out.data(), proprio, P, ix.proprio, B, c.proprio_dim, D);
    if (KT) stem_forward(P, B, patches);
    for (int b = 0; b < B; ++b) {
      T* xb = x0.data() + std::size_t(b) * Tn * D;
      std::memcpy(xb, patch_out.data() + std::size_t(b) * CP * D, sizeof(T) * CP * D);
      if (KT)
        std::memcpy(xb + std::size_t(CP) * D, kp_out.data() + std::size_t(b) * KT * D,
                    sizeof(T) * KT * D);
      std::memcpy(xb + std::size_t(CP + KT) * D, word_out.data() + std::size_t(b) * Lw * D,
                  sizeof(T) * Lw * D);
      std::memcpy(xb + std::size_t(CP + KT + Lw) * D, prop_out.data() + std::size_t(b) * D,
                  sizeof(T) * D);
    }
    positions_forward(x0.data(), P + ix.pos, B, Tn, D);
  }

  // Copies rows in place so that sequence b of B holds row obs_of[b] (row 0 for all when
  // obs_of is null). obs_of is non-decreasing with obs_of[b] <= b, so filling from the
  // last sequence down never overwrites a row still to be read.
  static void spread(T* x, int B, const int* obs_of, std::int64_t rowsz) {
    for (int b = B - 1; b >= 1; --b) {
      const int src = obs_of ? obs_of[b] : 0;
      if (src != b) std::memcpy(x + b * rowsz, x + src * rowsz, sizeof(T) * rowsz);
    }
  }

  // Backbone over B sequences whose embeddings are in x0. With `replicate` (inference),
  // x0 holds the observations the B sequences share: sequence b's is row obs_of[b]
  // (non-decreasing, obs_of[b] <= b; null: one observation, row 0, for all). Layers below
  // `shared_until` run once per observation and are then copied to its sequences (they
  // differ only from the first perturbed layer on).
  void backbone(const T* P, int B, bool replicate, int shared_until, const Perturb* pert,
                const int* obs_of = nullptr) {
    const std::int64_t rowsz = std::int64_t(Tn) * D;
    const int G = obs_of ? obs_of[B - 1] + 1 : 1;  // observations in x0
    if (!replicate) shared_until = 0;
    if (replicate && shared_until <= 0) spread(x0.data(), B, obs_of, rowsz);
    observe("inp_embd", -1, x0.data(), B * Tn, D);
    for (int l = 0; l < c.layers; ++l) {
      const int nb = l < shared_until ? G : B;
      const int N = nb * Tn;
      const BBlock& w = ix.blocks[l];
      BlockActs<T>& a = blocks[l];
      const T* xin = l ? blocks[l - 1].out.data() : x0.data();
      layernorm_forward(a.ln1.data(), a.ln1_m.data(), a.ln1_r.data(), xin, P + w.ln1.g, P + w.ln1.b,
                        N, D);
      lin(a.qkv.data(), a.ln1.data(), P, w.qkv, N, D, 3 * D);
      AttentionShape s{nb, Tn, Tn, D, NH, 3 * D, 3 * D, 3 * D, nullptr, train};
      attention_forward(a.ao.data(), a.att.data(), a.qkv.data(), a.qkv.data() + D,
                        a.qkv.data() + 2 * D, s);
      lin(a.x1.data(), a.ao.data(), P, w.proj, N, D, D);
      add_to(a.x1.data(), xin, std::int64_t(N) * D);
      layernorm_forward(a.ln2.data(), a.ln2_m.data(), a.ln2_r.data(), a.x1.data(), P + w.ln2.g,
                        P + w.ln2.b, N, D);
      lin(a.h.data(), a.ln2.data(), P, w.fc1, N, D, F);
      gelu_forward(a.g.data(), a.h.data(), std::int64_t(N) * F);
      observe("backbone.mlp.hidden", l, a.g.data(), N, F);
      const bool site = pert && l >= pert->l0 && l < pert->l1;
      const int nl = pert ? pert->l1 - pert->l0 : 0;
      if constexpr (std::is_same_v<T, float>) {
        if (site && pert->direct)
          for (int b = 0; b < nb; ++b)
            if (pert->sample[b] >= 0)
              add_to(
                  a.g.data() + std::int64_t(b) * Tn * F,
                  pert->eps_at(b) + (std::int64_t(pert->sample[b]) * nl + (l - pert->l0)) * Tn * F,
                  std::int64_t(Tn) * F);
      }
      lin(a.out.data(), a.g.data(), P, w.fc2, N, F, D);
      if constexpr (std::is_same_v<T, float>) {
        // fc2(g + eps) = fc2(g) + W2·eps: the episode's precomputed term.
        if (site && !pert->direct)
          for (int b = 0; b < nb; ++b)
            if (pert->sample[b] >= 0)
              add_to(
                  a.out.data() + b * rowsz,
                  pert->w2eps_at(b) + (std::int64_t(pert->sample[b]) * nl + (l - pert->l0)) * rowsz,
                  rowsz);
      }
      add_to(a.out.data(), a.x1.data(), std::int64_t(N) * D);
      if (nb < B && l + 1 == shared_until) spread(a.out.data(), B, obs_of, rowsz);
      observe("backbone.out", l, a.out.data(), B * Tn, D);
    }
    layernorm_forward(mem.data(), mem_m.data(), mem_r.data(), blocks.back().out.data(),
                      P + ix.ln_f.g, P + ix.ln_f.b, B * Tn, D);
    observe("backbone.norm", -1, mem.data(), B * Tn, D);
  }

  // Backward of backbone() (training: no sharing, no perturbation) given dmem.
  void backbone_backward(const T* P, T* G, int B, const T* patches, const std::int32_t* words,
                         const T* proprio) {
    const int N = B * Tn;
    const std::size_t ND = std::size_t(N) * D;
    zero(dx, ND);
    layernorm_backward(dx.data(), G + ix.ln_f.g, G + ix.ln_f.b, dmem.data(),
                       blocks.back().out.data(), mem_m.data(), mem_r.data(), P + ix.ln_f.g, N, D);
    for (int l = c.layers - 1; l >= 0; --l) {
      const BBlock& w = ix.blocks[l];
      BlockActs<T>& a = blocks[l];
      const T* xin = l ? blocks[l - 1].out.data() : x0.data();
      std::memcpy(dx1.data(), dx.data(), sizeof(T) * ND);
      zero(dln, ND);
      mlp_backward(dln.data(), MlpGrads<T>{G + w.fc1.w, G + w.fc1.b, G + w.fc2.w, G + w.fc2.b},
                   dx.data(), a.ln2.data(), a.h.data(), a.g.data(),
                   MlpParams<T>{P + w.fc1.w, P + w.fc1.b, P + w.fc2.w, P + w.fc2.b}, dhid.data(), N,
                   D, F);
      layernorm_backward(dx1.data(), G + w.ln2.g, G + w.ln2.b, dln.data(), a.x1.data(),
                         a.ln2_m.data(), a.ln2_r.data(), P + w.ln2.g, N, D);
      zero(dao, ND);
      linear_backward(dao.data(), G + w.proj.w, G + w.proj.b, dx1.data(), a.ao.data(), P + w.proj.w,
                      N, D, D);
      zero(dqkv, ND * 3);
      AttentionShape s{B, Tn, Tn, D, NH, 3 * D, 3 * D, 3 * D, nullptr};
      attention_backward(dqkv.data(), dqkv.data() + D, dqkv.data() + 2 * D, dao.data(),
                         a.att.data(), a.qkv.data(), a.qkv.data() + D, a.qkv.data() + 2 * D, s);
      zero(dln, ND);
      linear_backward(dln.data(), G + w.qkv.w, G + w.qkv.b, dqkv.data(), a.ln1.data(), P + w.qkv.w,
                      N, D, 3 * D);
      std::memcpy(dx.data(), dx1.data(), sizeof(T) * ND);
      layernorm_backward(dx.data(), G + w.ln1.g, G + w.ln1.b, dln.data(), xin, a.ln1_m.data(),
                         a.ln1_r.data(), P + w.ln1.g, N, D);
    }
    // dx = gradient of x0
    positions_backward(G + ix.pos, dx.data(), B, Tn, D);
    T* dp = dgather.data();
    T* dw = dp + std::size_t(B) * CP * D;
    T* dpr = dw + std::size_t(B) * Lw * D;
    for (int b = 0; b < B; ++b) {
      const T* xb = dx.data() + std::size_t(b) * Tn * D;
      std::memcpy(dp + std::size_t(b) * CP * D, xb, sizeof(T) * CP * D);
      if (KT)
        std::memcpy(dkp_out.data() + std::size_t(b) * KT * D, xb + std::size_t(CP) * D,
                    sizeof(T) * KT * D);
      std::memcpy(dw + std::size_t(b) * Lw * D, xb + std::size_t(CP + KT) * D, sizeof(T) * Lw * D);
      std::memcpy(dpr + std::size_t(b) * D, xb + std::size_t(CP + KT + Lw) * D, sizeof(T) * D);
    }
    if (KT) stem_backward(P, G, B);
    patch_embed_backward(G + ix.patch.w, G + ix.patch.b, dp, patches, B * CP, pd, D);
    embedding_backward(G + ix.word, words, dw, B * Lw, D);
    linear_backward<T>(nullptr, G + ix.proprio.w, G + ix.proprio.b, dpr, proprio, P + ix.proprio.w,
                       B, c.proprio_dim, D);
  }

  // Cross-attention keys and values of each head block over Bm memory sequences.
  void head_memory(const T* P, const HeadIx& hx, HeadWs<T>& w, const T* memory, int Bm) {
    for (int j = 0; j < c.head_layers; ++j)
      lin(w.blocks[j].kv.data(), memory, P, hx.blocks[j].ca_kv, Bm * Tn, D, 2 * D);
  }

  // One head pass over Bh chunks. xt [Bh·H, d] and t [Bh] for the flow head (unused for
  // L1); chunk b attends to memory sequence kv_map[b] (identity if null). Output in w.out.
  void head(const T* P, const HeadIx& hx, HeadWs<T>& w, int Bh, const int* kv_map, const T* xt,
            const T* t) {
    const int Nh = Bh * H;
    if (hx.flow) {
      // A query's chunks share one flow time per Euler step: its features (a sin and a cos
      // per feature, in double) are computed once and copied.
      for (int b = 0; b < Bh; ++b) {
        T* f = w.tfeat.data() + std::size_t(b) * Dt;
        if (b > 0 && t[b] == t[b - 1])
          std::memcpy(f, f - Dt, sizeof(T) * Dt);
        else
          time_features(f, t[b], Dt);
      }
      lin(w.tpre.data(), w.tfeat.data(), P, hx.time, Bh, Dt, D);
      gelu_forward(w.temb.data(), w.tpre.data(), std::int64_t(Bh) * D);
      lin(w.z0.data(), xt, P, hx.action_in, Nh, d, D);
      for (int b = 0; b < Bh; ++b)
        MapR<T>(w.z0.data() + std::size_t(b) * H * D, H, D).rowwise() +=
            detail::CMapV<T>(w.temb.data() + std::size_t(b) * D, D);
      positions_forward(w.z0.data(), P + hx.tokens, Bh, H, D);
    } else {
      for (int b = 0; b < Bh; ++b)
        std::memcpy(w.z0.data() + std::size_t(b) * H * D, P + hx.tokens, sizeof(T) * H * D);
    }
    const std::int64_t ND = std::int64_t(Nh) * D;
    for (int j = 0; j < c.head_layers; ++j) {
      const HBlock& p = hx.blocks[j];
      HBlockActs<T>& a = w.blocks[j];
      const T* zin = j ? w.blocks[j - 1].out.data() : w.z0.data();
      layernorm_forward(a.ln1.data(), a.ln1_m.data(), a.ln1_r.data(), zin, P + p.ln1.g, P + p.ln1.b,
                        Nh, D);
      lin(a.qkv.data(), a.ln1.data(), P, p.sa_qkv, Nh, D, 3 * D);
      AttentionShape ss{Bh, H, H, D, NH, 3 * D, 3 * D, 3 * D, nullptr, train};
      attention_forward(a.ao.data(), a.att.data(), a.qkv.data(), a.qkv.data() + D,
                        a.qkv.data() + 2 * D, ss);
      lin(a.z1.data(), a.ao.data(), P, p.sa_proj, Nh, D, D);
      add_to(a.z1.data(), zin, ND);
      layernorm_forward(a.ln2.data(), a.ln2_m.data(), a.ln2_r.data(), a.z1.data(), P + p.ln2.g,
                        P + p.ln2.b, Nh, D);
      lin(a.q.data(), a.ln2.data(), P, p.ca_q, Nh, D, D);
      AttentionShape cs{Bh, H, Tn, D, NH, D, 2 * D, 2 * D, kv_map, train};
      attention_forward(a.cao.data(), a.catt.data(), a.q.data(), a.kv.data(), a.kv.data() + D, cs);
      lin(a.z2.data(), a.cao.data(), P, p.ca_proj, Nh, D, D);
      add_to(a.z2.data(), a.z1.data(), ND);
      layernorm_forward(a.ln3.data(), a.ln3_m.data(), a.ln3_r.data(), a.z2.data(), P + p.ln3.g,
                        P + p.ln3.b, Nh, D);
      lin(a.h.data(), a.ln3.data(), P, p.fc1, Nh, D, Fh);  // mlp_forward, layer by layer
      gelu_forward(a.g.data(), a.h.data(), std::int64_t(Nh) * Fh);
      lin(a.out.data(), a.g.data(), P, p.fc2, Nh, Fh, D);
      add_to(a.out.data(), a.z2.data(), ND);
    }
    layernorm_forward(w.zf.data(), w.zf_m.data(), w.zf_r.data(), w.blocks.back().out.data(),
                      P + hx.ln_f.g, P + hx.ln_f.b, Nh, D);
    lin(w.out.data(), w.zf.data(), P, hx.out, Nh, D, d);
  }

  // Backward of head() (training: kv_map identity, Bm = Bh) given dout [Bh·H, d];
  // accumulates into G and into dmem.
  void head_backward(const T* P, T* G, const HeadIx& hx, HeadWs<T>& w, int Bh, const T* xt,
                     const T* dout) {
    const int Nh = Bh * H, Nm = Bh * Tn;
    const std::size_t ND = std::size_t(Nh) * D;
    zero(w.dln, ND);
    linear_backward(w.dln.data(), G + hx.out.w, G + hx.out.b, dout, w.zf.data(), P + hx.out.w, Nh,
                    D, d);
    zero(w.dz, ND);
    layernorm_backward(w.dz.data(), G + hx.ln_f.g, G + hx.ln_f.b, w.dln.data(),
                       w.blocks.back().out.data(), w.zf_m.data(), w.zf_r.data(), P + hx.ln_f.g, Nh,
                       D);
    for (int j = c.head_layers - 1; j >= 0; --j) {
      const HBlock& p = hx.blocks[j];
      HBlockActs<T>& a = w.blocks[j];
      const T* zin = j ? w.blocks[j - 1].out.data() : w.z0.data();
      // out = z2 + mlp(ln3(z2))
      std::memcpy(w.dz1.data(), w.dz.data(), sizeof(T) * ND);
      zero(w.dln, ND);
      mlp_backward(w.dln.data(), MlpGrads<T>{G + p.fc1.w, G + p.fc1.b, G + p.fc2.w, G + p.fc2.b},
                   w.dz.data(), a.ln3.data(), a.h.data(), a.g.data(),
                   MlpParams<T>{P + p.fc1.w, P + p.fc1.b, P + p.fc2.w, P + p.fc2.b}, w.dhid.data(),
                   Nh, D, Fh);
      layernorm_backward(w.dz1.data(), G + p.ln3.g, G + p.ln3.b, w.dln.data(), a.z2.data(),
                         a.ln3_m.data(), a.ln3_r.data(), P + p.ln3.g, Nh, D);
      // z2 = z1 + proj(cross(q(ln2(z1)), kv(mem)))
      zero(w.dao, ND);
      linear_backward(w.dao.data(), G + p.ca_proj.w, G + p.ca_proj.b, w.dz1.data(), a.cao.data(),
                      P + p.ca_proj.w, Nh, D, D);
      zero(w.dq, ND);
      zero(w.dkv, std::size_t(Nm) * 2 * D);
      AttentionShape cs{Bh, H, Tn, D, NH, D, 2 * D, 2 * D, nullptr};
      attention_backward(w.dq.data(), w.dkv.data(), w.dkv.data() + D, w.dao.data(), a.catt.data(),
                         a.q.data(), a.kv.data(), a.kv.data() + D, cs);
      linear_backward(dmem.data(), G + p.ca_kv.w, G + p.ca_kv.b, w.dkv.data(), mem.data(),
                      P + p.ca_kv.w, Nm, D, 2 * D);
      zero(w.dln, ND);
      linear_backward(w.dln.data(), G + p.ca_q.w, G + p.ca_q.b, w.dq.data(), a.ln2.data(),
                      P + p.ca_q.w, Nh, D, D);
      layernorm_backward(w.dz1.data(), G + p.ln2.g, G + p.ln2.b, w.dln.data(), a.z1.data(),
                         a.ln2_m.data(), a.ln2_r.data(), P + p.ln2.g, Nh, D);
      // z1 = zin + proj(self(ln1(zin)))
      zero(w.dao, ND);
      linear_backward(w.dao.data(), G + p.sa_proj.w, G + p.sa_proj.b, w.dz1.data(), a.ao.data(),
                      P + p.sa_proj.w, Nh, D, D);
      zero(w.dqkv, ND * 3);
      AttentionShape ss{Bh, H, H, D, NH, 3 * D, 3 * D, 3 * D, nullptr};
      attention_backward(w.dqkv.data(), w.dqkv.data() + D, w.dqkv.data() + 2 * D, w.dao.data(),
                         a.att.data(), a.qkv.data(), a.qkv.data() + D, a.qkv.data() + 2 * D, ss);
      zero(w.dln, ND);
      linear_backward(w.dln.data(), G + p.sa_qkv.w, G + p.sa_qkv.b, w.dqkv.data(), a.ln1.data(),
                      P + p.sa_qkv.w, Nh, D, 3 * D);
      std::memcpy(w.dz.data(), w.dz1.data(), sizeof(T) * ND);
      layernorm_backward(w.dz.data(), G + p.ln1.g, G + p.ln1.b, w.dln.data(), zin, a.ln1_m.data(),
                         a.ln1_r.data(), P + p.ln1.g, Nh, D);
    }
    // dz = gradient of z0
    positions_backward(G + hx.tokens, w.dz.data(), Bh, H, D);  // flow.pos, or l1.queries
    if (hx.flow) {
      linear_backward<T>(nullptr, G + hx.action_in.w, G + hx.action_in.b, w.dz.data(), xt,
                         P + hx.action_in.w, Nh, d, D);
      zero(w.dtemb, std::size_t(Bh) * D);
      for (int b = 0; b < Bh; ++b)
        detail::MapV<T>(w.dtemb.data() + std::size_t(b) * D, D) +=
            CMapR<T>(w.dz.data() + std::size_t(b) * H * D, H, D).colwise().sum();
      zero(w.dtpre, std::size_t(Bh) * D);
      gelu_backward(w.dtpre.data(), w.tpre.data(), w.dtemb.data(), std::int64_t(Bh) * D);
      linear_backward<T>(nullptr, G + hx.time.w, G + hx.time.b, w.dtpre.data(), w.tfeat.data(),
                         P + hx.time.w, Bh, Dt, D);
    }
  }
};

}  // namespace

namespace {
constexpr float kWaypointScale = 0.05f;  // metres: where the squash turns from linear to bounded
}

std::array<float, 3> squash_waypoint(const std::array<float, 3>& o) {
  const float r = std::sqrt(o[0] * o[0] + o[1] * o[1] + o[2] * o[2]);
  const float k = 1.f / (r + kWaypointScale);
  return {o[0] * k, o[1] * k, o[2] * k};
}

std::array<float, 3> unsquash_waypoint(const std::array<float, 3>& y) {
  const float n = std::min(0.999f, std::sqrt(y[0] * y[0] + y[1] * y[1] + y[2] * y[2]));
  const float k = kWaypointScale / (1.f - n);  // |o| = scale·n / (1 − n)
  return {y[0] * k, y[1] * k, y[2] * k};
}

std::array<float, 3> waypoint_from_memory(const Weights& weights, const float* sequence) {
  const ModelConfig& c = weights.config;
  if (!c.waypoint_head) throw std::invalid_argument("these weights have no waypoint head");
  const float* proprio_row = sequence + std::size_t(c.tokens() - 1) * c.width;  // last token
  std::array<float, 3> y{};
  linear_forward(y.data(), proprio_row, weights.tensor("waypoint.w"), weights.tensor("waypoint.b"),
                 1, c.width, 3);
  return unsquash_waypoint(y);
}

// ---- training graph ----------------------------------------------------------------------
template <class T>
struct Graph<T>::Impl {
  Net<T> net;
  V<T> xt, target, dout;
  V<T> wp_in, wp_out, dwp_in, dwp_out;  // waypoint head: [B, D], [B, 3]
  double waypoint_weight = 1;
  Impl(const ModelConfig& c, const std::vector<TensorInfo>& layout, int max_batch)
      : net(c, layout, max_batch, max_batch, max_batch, true) {
    const std::size_t n = std::size_t(max_batch) * c.horizon * c.action_dim;
    xt.resize(n);
    target.resize(n);
    dout.resize(n);
    if (c.waypoint_head) {
      wp_in.resize(std::size_t(max_batch) * c.width);
      dwp_in.resize(std::size_t(max_batch) * c.width);
      wp_out.resize(std::size_t(max_batch) * 3);
      dwp_out.resize(std::size_t(max_batch) * 3);
    }
  }
};

template <class T>
Graph<T>::Graph(const ModelConfig& config, const std::vector<TensorInfo>& layout, int max_batch)
    : impl_(std::make_unique<Impl>(config, layout, max_batch)) {}
template <class T>
Graph<T>::~Graph() = default;

template <class T>
void Graph<T>::set_waypoint_weight(double weight) {
  impl_->waypoint_weight = weight;
}

template <class T>
const T* Graph<T>::flow_output() const {
  return impl_->net.flow_ws.out.data();
}
template <class T>
const T* Graph<T>::l1_output() const {
  return impl_->net.l1_ws.out.data();
}

template <class T>
Losses Graph<T>::run(const T* P, T* G, const Batch<T>& batch) {
  Net<T>& net = impl_->net;
  const ModelConfig& c = net.c;
  const int B = batch.B;
  if (B < 1 || B > net.maxB) throw std::invalid_argument("batch size out of range");
  const int Hd = c.horizon * c.action_dim;
  const std::size_t n = std::size_t(B) * Hd;
  net.embed(P, B, batch.patches.data(), batch.words.data(), batch.proprio.data());
  net.backbone(P, B, false, 0, nullptr);
  if (G) zero(net.dmem, std::size_t(B) * net.Tn * net.D);
  Losses L;
  if (c.flow_head) {
    // Rectified flow: x_t = (1 − t)·x0 + t·a, target velocity a − x0.
    for (int b = 0; b < B; ++b) {
      const T t = batch.time[b];
      for (int i = 0; i < Hd; ++i) {
        const std::size_t k = std::size_t(b) * Hd + i;
        impl_->xt[k] = (T(1) - t) * batch.noise[k] + t * batch.actions[k];
        impl_->target[k] = batch.actions[k] - batch.noise[k];
      }
    }
    net.head_memory(P, net.ix.flow, net.flow_ws, net.mem.data(), B);
    net.head(P, net.ix.flow, net.flow_ws, B, nullptr, impl_->xt.data(), batch.time.data());
    double sum = 0;
    const T* v = net.flow_ws.out.data();
    for (std::size_t k = 0; k < n; ++k) {
      const T e = v[k] - impl_->target[k];
      sum += double(e) * double(e);
      impl_->dout[k] = T(2) * e / T(n);
    }
    L.flow = sum / double(n);
    if (G)
      net.head_backward(P, G, net.ix.flow, net.flow_ws, B, impl_->xt.data(), impl_->dout.data());
  }
  if (c.l1_head) {
    net.head_memory(P, net.ix.l1, net.l1_ws, net.mem.data(), B);
    net.head(P, net.ix.l1, net.l1_ws, B, nullptr, nullptr, nullptr);
    double sum = 0;
    const T* y = net.l1_ws.out.data();
    for (std::size_t k = 0; k < n; ++k) {
      const T e = y[k] - batch.actions[k];
      sum += std::abs(double(e));
      impl_->dout[k] = (e > 0 ? T(1) : e < 0 ? T(-1) : T(0)) / T(n);
    }
    L.l1 = sum / double(n);
    if (G) net.head_backward(P, G, net.ix.l1, net.l1_ws, B, nullptr, impl_->dout.data());
  }
  L.total = L.flow + L.l1;
  if (c.waypoint_head && !batch.waypoint.empty()) {
    // Read from the proprio token (the last of each sequence), which sees the whole
    // image through attention and knows where the TCP is.
    Impl& m = *impl_;
    const int D = net.D, Tn = net.Tn;
    for (int b = 0; b < B; ++b)
      std::memcpy(m.wp_in.data() + std::size_t(b) * D,
                  net.mem.data() + (std::size_t(b) * Tn + Tn - 1) * D, sizeof(T) * D);
    const Lin& w = net.ix.waypoint;
    linear_forward(m.wp_out.data(), m.wp_in.data(), P + w.w, P + w.b, B, D, 3);
    double sum = 0;
    const T scale = T(2 * m.waypoint_weight / (3.0 * B));
    for (int k = 0; k < 3 * B; ++k) {
      const T e = m.wp_out[k] - batch.waypoint[k];
      sum += double(e) * double(e);
      m.dwp_out[k] = scale * e;
    }
    L.waypoint = sum / (3.0 * B);
    L.total += m.waypoint_weight * L.waypoint;
    if (G) {
      zero(m.dwp_in, std::size_t(B) * D);
      linear_backward(m.dwp_in.data(), G + w.w, G + w.b, m.dwp_out.data(), m.wp_in.data(), P + w.w,
                      B, D, 3);
      for (int b = 0; b < B; ++b)
        add_to(net.dmem.data() + (std::size_t(b) * Tn + Tn - 1) * D,
               m.dwp_in.data() + std::size_t(b) * D, D);
    }
  }
  if (G)
    net.backbone_backward(P, G, B, batch.patches.data(), batch.words.data(), batch.proprio.data());
  return L;
}

template class Graph<float>;
template class Graph<double>;

// ---- inference ---------------------------------------------------------------------------
struct InferenceState::Impl {
  const Weights* weights;
  QueryConfig q;
  int l0 = 0, l1 = 0;
  int Bm = 0, Bh = 0;
  std::uint64_t seed = 0;
  int step = 0;
  bool direct = false;
  bool unbatched = false;
  // Three independent streams, so what the robot executes (the nominal chunk) depends on
  // the episode seed alone: not on K, sigma, the perturbed layers, or whether sampling is
  // on. With one shared stream, the eps drawn at reset shifted every later start noise.
  Rng eps_rng, start_rng, sampled_rng;
  // The weights' linear layers packed for gemm_packed (model/gemm.hpp): once per state,
  // as the weights are constant while states made from them live.
  Packs packs;
  Net<float> net;
  V<float> eps, w2eps;        // [K, l1-l0, T, F], [K, l1-l0, T, D]
  V<float> patches, proprio;  // [1, CP, pd], [1, 8]
  AlignedVector<std::int32_t> words;
  V<float> x, t, start;  // [Bh, H, d], [Bh], [H, d]
  std::vector<int> kv_map, sample;
  // With two or more threads a query runs as two halves side by side: the backbone's
  // sequences [0, M1) in `net` and [M1, Bm) in `second_net`, the head's chunks [0, B1) in
  // the head workspace of `net` and [B1, Bh) in `second_half`. Its products are too small
  // to gain from splitting each one over the threads (docs/model.md, "Threads"). Both are
  // allocated by the first query that runs in halves, so one-thread states do not pay.
  std::unique_ptr<Net<float>> second_net;
  HeadWs<float> second_half;

  void allocate_halves() {
    if (second_net) return;
    second_net =
        std::make_unique<Net<float>>(weights->config, weights->tensors, (1 + q.K) / 2, 1, 1, false);
    second_net->packs = &packs;
    net.alloc_head(second_half, q.head == Head::flow);
  }

  static int chunks(const QueryConfig& q) {
    return q.head == Head::flow && q.sampling ? 1 + 2 * q.K : 1 + q.K;
  }
  Impl(const Weights& w, const QueryConfig& cfg)
      : weights(&w),
        q(cfg),
        packs(w.tensors, w.data.data()),
        net(w.config, w.tensors, 1 + cfg.K, chunks(cfg), 1 + cfg.K, false) {
    net.packs = &packs;
    const ModelConfig& c = w.config;
    l0 = q.site_begin;
    l1 = q.site_end < 0 ? c.layers : q.site_end;
    Bm = 1 + q.K;
    Bh = chunks(q);
    const std::size_t nl = std::size_t(l1 - l0);
    eps.resize(std::size_t(q.K) * nl * c.tokens() * c.mlp);
    w2eps.resize(std::size_t(q.K) * nl * c.tokens() * c.width);
    patches.resize(std::size_t(c.cameras) * c.patches_per_camera() * c.patch_dim());
    proprio.resize(c.proprio_dim);
    words.resize(c.max_words);
    x.resize(std::size_t(Bh) * c.horizon * c.action_dim);
    t.resize(Bh);
    start.resize(std::size_t(c.horizon) * c.action_dim);
    kv_map.resize(Bh);
    for (int j = 0; j < Bh; ++j) kv_map[j] = j <= q.K ? j : 0;  // sampled chunks read the nominal
    sample.resize(Bm);
    for (int b = 0; b < Bm; ++b) sample[b] = b - 1;  // sequence 0 nominal, b → sample b − 1
  }

  void reset(std::uint64_t s) {
    // Apply the thread count before the first product: Eigen's GEMM blocking depends on
    // it, and W2·eps computed under Eigen's default would differ in the last bits from the
    // same episode's W2·eps after a query has set it (replays must reproduce recordings).
    (void)threads();
    seed = s;
    step = 0;
    eps_rng.reseed(Rng::mix(s, 1));
    start_rng.reseed(Rng::mix(s, 2));
    sampled_rng.reseed(Rng::mix(s, 3));
    const ModelConfig& c = weights->config;
    const int Tn = c.tokens(), F = c.mlp, D = c.width, nl = l1 - l0;
    for (auto& e : eps) e = float(q.sigma * eps_rng.normal());
    for (int k = 0; k < q.K; ++k)
      for (int l = 0; l < nl; ++l) {
        const std::size_t i = std::size_t(k) * nl + l;
        MapR<float>(w2eps.data() + i * Tn * D, Tn, D).noalias() =
            CMapR<float>(eps.data() + i * Tn * F, Tn, F) *
            CMapR<float>(weights->data.data() + net.ix.blocks[l0 + l].fc2.w, F, D);
      }
  }

  // One observation's inputs: patches [cameras·P, patch_dim], words [max_words], proprio
  // [8] normalised with the config's mean and std.
  static void load_inputs(const Weights& w, const Observation& obs, float* patches,
                          std::int32_t* words, float* proprio) {
    const ModelConfig& c = w.config;
    if (obs.image_size != c.image_size || !obs.agentview || !obs.wrist)
      throw std::invalid_argument("observation images must be " + std::to_string(c.image_size) +
                                  "x" + std::to_string(c.image_size) + " RGB");
    patchify(patches, obs.agentview, c.image_size, c.image_size, c.patch);
    if (c.cameras > 1)
      patchify(patches + std::size_t(c.patches_per_camera()) * c.patch_dim(), obs.wrist,
               c.image_size, c.image_size, c.patch);
    const auto ids = w.vocab.encode(obs.instruction, c.max_words);
    std::copy(ids.begin(), ids.end(), words);
    for (int i = 0; i < c.proprio_dim; ++i)
      proprio[i] = (obs.proprio[i] - c.proprio_mean[i]) / c.proprio_std[i];
  }

  // This query's flow start noises into xs [Bh, H, d]: one x0 for the nominal and the K
  // perturbed chunks from the start stream, K more for the sampled chunks from the
  // sampled stream. Scaled after the draw, so no stream depends on the scales.
  void draw_start(float* xs) {
    const std::size_t Hd = start.size();
    for (auto& v : start) v = q.start_noise_scale * float(start_rng.normal());
    for (int j = 0; j <= q.K; ++j) std::memcpy(xs + j * Hd, start.data(), sizeof(float) * Hd);
    for (int j = q.K + 1; j < Bh; ++j)
      for (std::size_t i = 0; i < Hd; ++i)
        xs[j * Hd + i] = q.sampled_start_noise_scale * float(sampled_rng.normal());
  }
};

InferenceState::InferenceState(const Weights& weights, const QueryConfig& config,
                               std::uint64_t episode_seed) {
  const ModelConfig& c = weights.config;
  const int end = config.site_end < 0 ? c.layers : config.site_end;
  // K = 0 is the nominal chunk alone: what the policy costs without a chunk-drawing
  // detector (the consistency detector needs nothing more; bench_detector_cost).
  if (config.K < 0 || config.K > 64) throw std::invalid_argument("K must be 0..64");
  if (!(config.sigma >= 0)) throw std::invalid_argument("sigma must be >= 0");
  if (!(config.start_noise_scale >= 0))
    throw std::invalid_argument("start_noise_scale must be >= 0");
  if (!(config.sampled_start_noise_scale >= 0))
    throw std::invalid_argument("sampled_start_noise_scale must be >= 0");
  if (config.site_begin < 0 || end > c.layers || config.site_begin >= end)
    throw std::invalid_argument("perturbation layers [" + std::to_string(config.site_begin) + ", " +
                                std::to_string(end) + ") outside the backbone's 0.." +
                                std::to_string(c.layers));
  if (config.head == Head::flow && !c.flow_head)
    throw std::invalid_argument("these weights have no flow head");
  if (config.head == Head::l1 && !c.l1_head)
    throw std::invalid_argument("these weights have no l1 head");
  impl_ = std::make_unique<Impl>(weights, config);
  impl_->reset(episode_seed);
}
InferenceState::~InferenceState() = default;
InferenceState::InferenceState(InferenceState&&) noexcept = default;
InferenceState& InferenceState::operator=(InferenceState&&) noexcept = default;
void InferenceState::reset(std::uint64_t episode_seed) { impl_->reset(episode_seed); }
const QueryConfig& InferenceState::config() const { return impl_->q; }
int InferenceState::step() const { return impl_->step; }
void InferenceState::set_direct_perturbation(bool direct) { impl_->direct = direct; }
void InferenceState::set_unbatched(bool unbatched) { impl_->unbatched = unbatched; }
const float* InferenceState::site_noise(int k, int layer) const {
  const auto& s = *impl_;
  if (k < 0 || k >= s.q.K || layer < s.l0 || layer >= s.l1) return nullptr;
  const ModelConfig& c = s.weights->config;
  return s.eps.data() + (std::size_t(k) * (s.l1 - s.l0) + (layer - s.l0)) * c.tokens() * c.mlp;
}

void query(const Weights& weights, InferenceState& state, const Observation& obs, QueryResult& out,
           const Observer& observer) {
  InferenceState::Impl& s = *state.impl_;
  if (s.weights != &weights)
    throw std::invalid_argument("InferenceState was made for other weights");
  const ModelConfig& c = weights.config;
  // Inputs (one observation, shared by all sequences).
  InferenceState::Impl::load_inputs(weights, obs, s.patches.data(), s.words.data(),
                                    s.proprio.data());
  Net<float>& net = s.net;
  net.cb = &observer;
  const float* P = weights.data.data();
  const int H = c.horizon, d = c.action_dim;
  const int Hd = H * d, K = s.q.K, Tn = c.tokens();

  Perturb pert{s.sample.data(), s.l0, s.l1, s.eps.data(), s.w2eps.data(), s.direct};
  const HeadIx& hx = s.q.head == Head::flow ? net.ix.flow : net.ix.l1;
  HeadWs<float>& hw = s.q.head == Head::flow ? net.flow_ws : net.l1_ws;

  // Backbone for 1 + K sequences; then the head's cross-attention K/V, once per query.
  // On two threads in halves (InferenceState::Impl), except with an observer: it sees
  // every layer's rows of all sequences at once, so then the backbone runs whole.
  const bool halves = !s.unbatched && threads() >= 2 && s.Bm >= 2;
  if (halves) s.allocate_halves();
  if (halves && !observer) {
    const int M1 = s.Bm - s.Bm / 2;
    Perturb pert2 = pert;
    pert2.sample = s.sample.data() + M1;
    Net<float>& net2 = *s.second_net;
#pragma omp parallel sections num_threads(2)
    {
#pragma omp section
      {
        net.embed(P, 1, s.patches.data(), s.words.data(), s.proprio.data());
        net.backbone(P, M1, true, s.l0, &pert);
      }
#pragma omp section
      {
        net2.embed(P, 1, s.patches.data(), s.words.data(), s.proprio.data());
        net2.backbone(P, s.Bm - M1, true, s.l0, &pert2);
      }
    }
    std::memcpy(net.mem.data() + std::size_t(M1) * Tn * c.width, net2.mem.data(),
                sizeof(float) * std::size_t(s.Bm - M1) * Tn * c.width);
    net.head_memory(P, hx, hw, net.mem.data(), s.Bm);
  } else if (!s.unbatched) {
    net.embed(P, 1, s.patches.data(), s.words.data(), s.proprio.data());
    net.backbone(P, s.Bm, true, s.l0, &pert);
    net.head_memory(P, hx, hw, net.mem.data(), s.Bm);
  } else {
    // Reference path for tests: one sequence at a time, then K/V from the stacked outputs.
    static thread_local V<float> mem_all;
    mem_all.resize(std::size_t(s.Bm) * Tn * c.width);
    for (int b = 0; b < s.Bm; ++b) {
      Perturb one = pert;
      one.sample = &s.sample[b];
      net.embed(P, 1, s.patches.data(), s.words.data(), s.proprio.data());
      net.backbone(P, 1, true, 0, &one);
      std::memcpy(mem_all.data() + std::size_t(b) * Tn * c.width, net.mem.data(),
                  sizeof(float) * Tn * c.width);
    }
    net.head_memory(P, hx, hw, mem_all.data(), s.Bm);
  }

  out.K = K, out.H = H, out.d = d;
  out.nominal.resize(Hd);
  out.perturbed.resize(std::size_t(K) * Hd);
  const bool sampled = s.q.head == Head::flow && s.q.sampling;
  out.sampled.resize(sampled ? std::size_t(K) * Hd : 0);

  const int B1 = s.Bh - s.Bh / 2;  // chunks [0, B1) in hw, [B1, Bh) in second_half
  if (halves)
    for (int j = 0; j < c.head_layers; ++j)
      std::memcpy(s.second_half.blocks[j].kv.data(), hw.blocks[j].kv.data(),
                  sizeof(float) * std::size_t(s.Bm) * Tn * 2 * c.width);
  auto run_head = [&](const float* xt, const float* t) {
    if (halves) {
#pragma omp parallel sections num_threads(2)
      {
#pragma omp section
        net.head(P, hx, hw, B1, s.kv_map.data(), xt, t);
#pragma omp section
        net.head(P, hx, s.second_half, s.Bh - B1, s.kv_map.data() + B1,
                 xt ? xt + std::size_t(B1) * Hd : nullptr, t ? t + B1 : nullptr);
      }
      std::memcpy(hw.out.data() + std::size_t(B1) * Hd, s.second_half.out.data(),
                  sizeof(float) * std::size_t(s.Bh - B1) * Hd);
      return;
    }
    if (!s.unbatched) {
      net.head(P, hx, hw, s.Bh, s.kv_map.data(), xt, t);
      return;
    }
    static thread_local V<float> outs;
    outs.resize(std::size_t(s.Bh) * Hd);
    for (int j = 0; j < s.Bh; ++j) {
      net.head(P, hx, hw, 1, &s.kv_map[j], xt ? xt + std::size_t(j) * Hd : nullptr,
               t ? t + j : nullptr);
      std::memcpy(outs.data() + std::size_t(j) * Hd, hw.out.data(), sizeof(float) * Hd);
    }
    std::memcpy(hw.out.data(), outs.data(), sizeof(float) * s.Bh * Hd);
  };

  if (s.q.head == Head::flow) {
    s.draw_start(s.x.data());
    const int steps = c.flow_steps;
    const float dt = 1.0f / float(steps);
    for (int st = 0; st < steps; ++st) {
      std::fill(s.t.begin(), s.t.end(), float(st) * dt);
      run_head(s.x.data(), s.t.data());
      MapR<float>(s.x.data(), s.Bh, Hd) += dt * CMapR<float>(hw.out.data(), s.Bh, Hd);
      net.observe("head.out", st, s.x.data(), s.Bh, Hd);
    }
    std::memcpy(out.nominal.data(), s.x.data(), sizeof(float) * Hd);
    std::memcpy(out.perturbed.data(), s.x.data() + Hd, sizeof(float) * K * Hd);
    if (sampled)
      std::memcpy(out.sampled.data(), s.x.data() + std::size_t(1 + K) * Hd, sizeof(float) * K * Hd);
  } else {
    run_head(nullptr, nullptr);
    net.observe("head.out", 0, hw.out.data(), s.Bh, Hd);
    std::memcpy(out.nominal.data(), hw.out.data(), sizeof(float) * Hd);
    std::memcpy(out.perturbed.data(), hw.out.data() + Hd, sizeof(float) * K * Hd);
  }
  net.cb = nullptr;
  ++s.step;
}

bool batchable(const QueryConfig& a, const QueryConfig& b) {
  return a.head == b.head && a.K == b.K && a.site_begin == b.site_begin &&
         a.site_end == b.site_end && (a.head == Head::l1 || a.sampling == b.sampling);
}

// The buffers of a batch of up to `robots` robots' queries of one shape: `net` holds every
// sequence and chunk (one half of them on two threads, `second_net` and `second_half` the
// other), the inputs are per robot, the maps per sequence or chunk.
struct BatchWorkspace::Impl {
  const Weights* weights = nullptr;
  Head head = Head::flow;
  int M = 0, C = 0;  // sequences (1 + K) and chunks per robot
  int robots = 0;
  std::unique_ptr<Net<float>> net, second_net;
  HeadWs<float> second_half;
  V<float> patches, proprio, x, t;    // [R, CP, pd], [R, 8], [R·C, H, d], [R·C]
  AlignedVector<std::int32_t> words;  // [R, max_words]
  // Per sequence: its perturbation sample (-1: nominal), its robot, its robot's noise;
  // obs_of2 the second half's sequences' observations, counted from its first robot.
  std::vector<int> sample, obs_of, obs_of2;
  std::vector<const float*> eps_of, w2eps_of;
  std::vector<int> kv_map;  // per chunk: the memory sequence it attends to

  void ensure(const Weights& w, Head h, int m, int c, int r, bool halves) {
    const bool same = weights == &w && head == h && M == m && C == c && robots >= r;
    if (same && (!halves || second_net)) return;
    if (!same) {
      weights = &w, head = h, M = m, C = c, robots = r;
      const ModelConfig& mc = w.config;
      net = std::make_unique<Net<float>>(mc, w.tensors, r * m, r * c, r * m, false);
      second_net.reset();
      patches.resize(std::size_t(r) * mc.cameras * mc.patches_per_camera() * mc.patch_dim());
      proprio.resize(std::size_t(r) * mc.proprio_dim);
      words.resize(std::size_t(r) * mc.max_words);
      x.resize(std::size_t(r) * c * mc.horizon * mc.action_dim);
      t.resize(std::size_t(r) * c);
      for (auto* v : {&sample, &obs_of, &obs_of2}) v->resize(std::size_t(r) * m);
      for (auto* v : {&eps_of, &w2eps_of}) v->resize(std::size_t(r) * m);
      kv_map.resize(std::size_t(r) * c);
    }
    if (halves) {
      second_net =
          std::make_unique<Net<float>>(w.config, w.tensors, std::max(1, r * m / 2), 1, 1, false);
      second_half = HeadWs<float>{};
      net->alloc_head(second_half, h == Head::flow);
    }
  }
};

BatchWorkspace::BatchWorkspace() : impl_(std::make_unique<Impl>()) {}
BatchWorkspace::~BatchWorkspace() = default;
BatchWorkspace::BatchWorkspace(BatchWorkspace&&) noexcept = default;
BatchWorkspace& BatchWorkspace::operator=(BatchWorkspace&&) noexcept = default;
int BatchWorkspace::capacity() const { return impl_->robots; }

void query_batch(const Weights& weights, BatchWorkspace& workspace,
                 std::span<InferenceState* const> states, std::span<const Observation> obs,
                 std::span<QueryResult> out) {
  const int R = int(states.size());
  if (obs.size() != states.size() || out.size() != states.size())
    throw std::invalid_argument("query_batch: " + std::to_string(states.size()) + " states, " +
                                std::to_string(obs.size()) + " observations and " +
                                std::to_string(out.size()) + " results");
  const ModelConfig& c = weights.config;
  for (int i = 0; i < R; ++i) {
    const std::string at = "query_batch: state " + std::to_string(i);
    if (!states[i]) throw std::invalid_argument(at + " is null");
    if (states[i]->impl_->weights != &weights)
      throw std::invalid_argument(at + ": InferenceState was made for other weights");
    for (int j = 0; j < i; ++j)
      if (states[j] == states[i])
        throw std::invalid_argument(at + " is state " + std::to_string(j));
    const InferenceState::Impl &si = *states[i]->impl_, &s0 = *states[0]->impl_;
    if (si.q.head != s0.q.head || si.q.K != s0.q.K || si.l0 != s0.l0 || si.l1 != s0.l1 ||
        si.Bh != s0.Bh)
      throw std::invalid_argument(at +
                                  " has another head, K, perturbed layers or sampling than state "
                                  "0 (see batchable)");
    if (obs[i].image_size != c.image_size || !obs[i].agentview || !obs[i].wrist)
      throw std::invalid_argument("query_batch: observation " + std::to_string(i) +
                                  ": images must be " + std::to_string(c.image_size) + "x" +
                                  std::to_string(c.image_size) + " RGB");
  }
  if (R == 0) return;
  const InferenceState::Impl& s0 = *states[0]->impl_;
  bool one_by_one = R == 1;
  for (int i = 0; i < R; ++i)
    one_by_one |= states[i]->impl_->unbatched || states[i]->impl_->direct != s0.direct;
  if (one_by_one) {
    for (int i = 0; i < R; ++i) query(weights, *states[i], obs[i], out[i]);
    return;
  }

  const int M = s0.Bm, C = s0.Bh, K = s0.q.K, S = R * M, CH = R * C;
  const int CP = c.cameras * c.patches_per_camera(), pd = c.patch_dim(), Lw = c.max_words;
  const int Hd = c.horizon * c.action_dim, Tn = c.tokens(), D = c.width;
  const bool halves = threads() >= 2;  // S >= 2 with two robots or more
  BatchWorkspace::Impl& ws = *workspace.impl_;
  ws.ensure(weights, s0.q.head, M, C, R, halves);
  Net<float>& net = *ws.net;
  net.packs = &s0.packs;  // the weights' packed layers: any state's serve
  const float* P = weights.data.data();

  for (int r = 0; r < R; ++r) {
    InferenceState::Impl::load_inputs(weights, obs[r], ws.patches.data() + std::size_t(r) * CP * pd,
                                      ws.words.data() + std::size_t(r) * Lw,
                                      ws.proprio.data() + std::size_t(r) * c.proprio_dim);
    const InferenceState::Impl& s = *states[r]->impl_;
    for (int j = 0; j < M; ++j) {
      const int b = r * M + j;  // robot r's nominal, then its K perturbed sequences
      ws.sample[b] = j - 1;
      ws.obs_of[b] = r;
      ws.eps_of[b] = s.eps.data();
      ws.w2eps_of[b] = s.w2eps.data();
    }
    for (int j = 0; j < C; ++j) ws.kv_map[r * C + j] = r * M + (j <= K ? j : 0);
  }
  Perturb pert{ws.sample.data(),  s0.l0, s0.l1, nullptr, nullptr, s0.direct, ws.eps_of.data(),
               ws.w2eps_of.data()};
  const HeadIx& hx = s0.q.head == Head::flow ? net.ix.flow : net.ix.l1;
  HeadWs<float>& hw = s0.q.head == Head::flow ? net.flow_ws : net.l1_ws;

  // Backbone: on two threads sequences [0, S1) in `net`, [S1, S) in `second_net`, each
  // embedding the observations of the robots its sequences belong to.
  if (halves) {
    const int S1 = S - S / 2, G1 = (S1 - 1) / M + 1, first2 = S1 / M;
    for (int b = S1; b < S; ++b) ws.obs_of2[b - S1] = b / M - first2;
    Perturb pert2 = pert;
    pert2.sample += S1;
    pert2.eps_of += S1;
    pert2.w2eps_of += S1;
    Net<float>& net2 = *ws.second_net;
    net2.packs = &s0.packs;
#pragma omp parallel sections num_threads(2)
    {
#pragma omp section
      {
        net.embed(P, G1, ws.patches.data(), ws.words.data(), ws.proprio.data());
        net.backbone(P, S1, true, s0.l0, &pert, ws.obs_of.data());
      }
#pragma omp section
      {
        net2.embed(P, R - first2, ws.patches.data() + std::size_t(first2) * CP * pd,
                   ws.words.data() + std::size_t(first2) * Lw,
                   ws.proprio.data() + std::size_t(first2) * c.proprio_dim);
        net2.backbone(P, S - S1, true, s0.l0, &pert2, ws.obs_of2.data());
      }
    }
    std::memcpy(net.mem.data() + std::size_t(S1) * Tn * D, net2.mem.data(),
                sizeof(float) * std::size_t(S - S1) * Tn * D);
  } else {
    net.embed(P, R, ws.patches.data(), ws.words.data(), ws.proprio.data());
    net.backbone(P, S, true, s0.l0, &pert, ws.obs_of.data());
  }
  net.head_memory(P, hx, hw, net.mem.data(), S);

  // Head: on two threads chunks [0, C1) in hw, [C1, CH) in second_half.
  const int C1 = CH - CH / 2;
  if (halves)
    for (int j = 0; j < c.head_layers; ++j)
      std::memcpy(ws.second_half.blocks[j].kv.data(), hw.blocks[j].kv.data(),
                  sizeof(float) * std::size_t(S) * Tn * 2 * D);
  auto run_head = [&](const float* xt, const float* t) {
    if (!halves) return net.head(P, hx, hw, CH, ws.kv_map.data(), xt, t);
#pragma omp parallel sections num_threads(2)
    {
#pragma omp section
      net.head(P, hx, hw, C1, ws.kv_map.data(), xt, t);
#pragma omp section
      net.head(P, hx, ws.second_half, CH - C1, ws.kv_map.data() + C1,
               xt ? xt + std::size_t(C1) * Hd : nullptr, t ? t + C1 : nullptr);
    }
    std::memcpy(hw.out.data() + std::size_t(C1) * Hd, ws.second_half.out.data(),
                sizeof(float) * std::size_t(CH - C1) * Hd);
  };

  const float* chunks = hw.out.data();
  if (s0.q.head == Head::flow) {
    for (int r = 0; r < R; ++r) states[r]->impl_->draw_start(ws.x.data() + std::size_t(r) * C * Hd);
    const int steps = c.flow_steps;
    const float dt = 1.0f / float(steps);
    for (int st = 0; st < steps; ++st) {
      std::fill(ws.t.begin(), ws.t.begin() + CH, float(st) * dt);
      run_head(ws.x.data(), ws.t.data());
      MapR<float>(ws.x.data(), CH, Hd) += dt * CMapR<float>(hw.out.data(), CH, Hd);
    }
    chunks = ws.x.data();
  } else {
    run_head(nullptr, nullptr);
  }
  const bool sampled = s0.q.head == Head::flow && s0.q.sampling;
  for (int r = 0; r < R; ++r) {
    const float* x = chunks + std::size_t(r) * C * Hd;
    QueryResult& o = out[r];
    o.K = K, o.H = c.horizon, o.d = c.action_dim;
    o.nominal.assign(x, x + Hd);
    o.perturbed.assign(x + Hd, x + std::size_t(1 + K) * Hd);
    if (sampled)
      o.sampled.assign(x + std::size_t(1 + K) * Hd, x + std::size_t(1 + 2 * K) * Hd);
    else
      o.sampled.clear();
    ++states[r]->impl_->step;
  }
}

namespace {

// Forward FLOPs of the parts a query or a training step repeats, each for one sequence:
// the embedding of an observation, one backbone layer, one head's K/V projections of the
// backbone tokens, and one head pass over the H action tokens.
struct ForwardFlops {
  double embed = 0, layer = 0, kv = 0, pass = 0;
};

ForwardFlops forward_flops(const ModelConfig& c) {
  const double D = c.width, Tn = c.tokens(), F = c.mlp, H = c.horizon, Fh = c.head_mlp;
  ForwardFlops f;
  f.embed = 2.0 * c.cameras * c.patches_per_camera() * c.patch_dim() * D;
  if (c.keypoints > 0) {
    const ConvShape s1 = stem_conv1(c, c.cameras), s2 = stem_conv2(c, c.cameras);
    f.embed += 2.0 * s1.rows() * s1.patch() * s1.Cout + 2.0 * s2.rows() * s2.patch() * s2.Cout +
               2.0 * c.cameras * 2 * c.keypoints * D;
  }
  f.layer = 2.0 * Tn * D * 3 * D + 4.0 * Tn * Tn * D + 2.0 * Tn * D * D + 4.0 * Tn * D * F;
  f.kv = 2.0 * Tn * D * 2 * D * c.head_layers;
  const double block = 2.0 * H * D * 3 * D + 4.0 * H * H * D + 2.0 * H * D * D * 3 +
                       4.0 * H * Tn * D + 4.0 * H * D * Fh;
  f.pass = block * c.head_layers + 2.0 * H * D * c.action_dim;
  return f;
}

}  // namespace

double query_flops(const ModelConfig& c, const QueryConfig& q) {
  const ForwardFlops f = forward_flops(c);
  const int Bm = 1 + q.K;
  const int Bh = q.head == Head::flow && q.sampling ? 1 + 2 * q.K : 1 + q.K;
  double total = f.embed;
  for (int l = 0; l < c.layers; ++l) total += f.layer * (l < q.site_begin ? 1 : Bm);
  const int passes = q.head == Head::flow ? c.flow_steps : 1;
  return total + f.kv * Bm + f.pass * Bh * passes;
}

double train_step_flops(const ModelConfig& c, int batch) {
  const ForwardFlops f = forward_flops(c);
  const int heads = int(c.flow_head) + int(c.l1_head);
  const double forward = f.embed + f.layer * c.layers + (f.kv + f.pass) * heads;
  return 3.0 * forward * batch;
}

}  // namespace qualm::model
