// The model's layers: one *_forward / *_backward pair each, in the style of llm.c.
//
// All tensors are contiguous row-major buffers; shapes are given as [rows, cols] in each
// comment (N = rows = batch·tokens). Every backward ACCUMULATES (+=) into its gradient
// outputs, so callers zero gradients once and residual branches add up naturally; a null
// gradient pointer means "not needed". Instantiated for float (training, inference) and
// double (gradient checks in tests/model_test.cpp).
#pragma once

#include <cstdint>

namespace qualm::model {

/// Threads the model uses (Eigen GEMM and its own OpenMP loops), process-wide. Default 1,
/// or the QUALM_MODEL_THREADS environment variable: on a machine shared with other busy
/// processes, OpenMP threads that wait on each other run many times slower than one
/// thread (see docs/model.md), so more threads are opt-in. Results are bit-for-bit
/// deterministic for a given thread count.
int threads();
void set_threads(int n);

// ---- linear: out[N,O] = in[N,I] · W[I,O] + b[O] -------------------------------------
template <class T>
void linear_forward(T* out, const T* in, const T* W, const T* b, int N, int I, int O);
template <class T>
void linear_backward(T* din, T* dW, T* db, const T* dout, const T* in, const T* W, int N, int I,
                     int O);

// ---- LayerNorm over the last dimension: out[N,D], mean[N], rstd[N] (saved for backward) --
template <class T>
void layernorm_forward(T* out, T* mean, T* rstd, const T* in, const T* gamma, const T* beta, int N,
                       int D);
template <class T>
void layernorm_backward(T* din, T* dgamma, T* dbeta, const T* dout, const T* in, const T* mean,
                        const T* rstd, const T* gamma, int N, int D);

// ---- GELU (tanh approximation), elementwise over n values ------------------------------
template <class T>
void gelu_forward(T* out, const T* in, std::int64_t n);
template <class T>
void gelu_backward(T* din, const T* in, const T* dout, std::int64_t n);

// ---- multi-head scaled dot-product attention (no mask) ---------------------------------
// For batch element b: queries q[b] [Tq, D] (row stride ldq), keys/values of memory
// sequence m = kv_map ? kv_map[b] : b: k[m], v[m] [Tk, D] (row strides ldk, ldv).
// Heads split D into NH slices of D/NH. out [B·Tq, D] (stride D) is the concatenation of
// heads; att [B, NH, Tq, Tk] keeps the softmax probabilities for the backward pass.
// Self-attention is q = k = v = thirds of one fused QKV buffer (ld = 3D); cross-attention
// takes q from the action tokens and k, v from the backbone tokens.
struct AttentionShape {
  int B = 1;                      // query sequences
  int Tq = 1;                     // query tokens per sequence
  int Tk = 1;                     // key tokens per memory sequence
  int D = 1;                      // model width
  int NH = 1;                     // heads
  int ldq = 0, ldk = 0, ldv = 0;  // row strides of q, k, v (0 = D)
  const int* kv_map = nullptr;    // [B] memory sequence per query sequence, or identity
  // Whether att is written (a backward pass reads it); inference passes false and att may
  // then be null. Forward passes in double always write it.
  bool keep_probabilities = true;
};
template <class T>
void attention_forward(T* out, T* att, const T* q, const T* k, const T* v, const AttentionShape& s);
// dq/dk/dv use the same strides as q/k/v. Scratch: none (allocation-free).
template <class T>
void attention_backward(T* dq, T* dk, T* dv, const T* dout, const T* att, const T* q, const T* k,
                        const T* v, const AttentionShape& s);

// ---- embedding lookup: out[N,D] = table[ids[n], :] (word embedding) --------------------
template <class T>
void embedding_forward(T* out, const std::int32_t* ids, const T* table, int N, int D);
template <class T>
void embedding_backward(T* dtable, const std::int32_t* ids, const T* dout, int N, int D);

// ---- learned positions: x[b, t, :] += pos[t, :] for x [B·Tn, D] -------------------------
template <class T>
void positions_forward(T* x, const T* pos, int B, int Tn, int D);
template <class T>
void positions_backward(T* dpos, const T* dx, int B, int Tn, int D);

// ---- patch embedding -------------------------------------------------------------------
// patchify: image U8 [H, W, 3] → patches [(H/p)·(W/p), p·p·3] in raster order, each
// value mapped to [-1, 1]. Not differentiable (it is the input); the embedding proper is
// a linear layer over the patches, patch_embed_forward / patch_embed_backward.
template <class T>
void patchify(T* patches, const std::uint8_t* image, int H, int W, int p);
template <class T>
void patch_embed_forward(T* out, const T* patches, const T* W, const T* b, int N, int patch_dim,
                         int D);
template <class T>
void patch_embed_backward(T* dW, T* db, const T* dout, const T* patches, int N, int patch_dim,
                          int D);

// ---- 2-D convolution (the keypoint stem) ----------------------------------------------
// NHWC images: in [N, H, W, Cin] → out [N·Ho·Wo, Cout] (= [N, Ho, Wo, Cout]), with
// Ho = (H + 2·pad − k)/stride + 1 (Wo alike), zero padding. Computed as im2col + one GEMM:
// col [N·Ho·Wo, k·k·Cin] (row = output pixel, column = (ky·k + kx)·Cin + ci) is kept for
// the backward pass; W [k·k·Cin, Cout], b [Cout].
struct ConvShape {
  int N = 1, H = 1, W = 1, Cin = 1, Cout = 1, k = 1, stride = 1, pad = 0;
  int Ho() const { return (H + 2 * pad - k) / stride + 1; }
  int Wo() const { return (W + 2 * pad - k) / stride + 1; }
  int rows() const { return N * Ho() * Wo(); }  // output pixels
  int patch() const { return k * k * Cin; }     // im2col columns
};
template <class T>
void conv2d_forward(T* out, T* col, const T* in, const T* W, const T* b, const ConvShape& s);
// din [N, H, W, Cin] (null: not needed, e.g. the image) accumulates through dcol
// [rows, patch] (scratch, overwritten).
template <class T>
void conv2d_backward(T* din, T* dW, T* db, T* dcol, const T* dout, const T* col, const T* W,
                     const ConvShape& s);

inline constexpr int kMaxKeypoints = 256;  // channels C of spatial_softmax_*

// ---- spatial softmax (Levine et al. 2016): feature maps → expected keypoint positions --
// in [N, H·W, C] (NHWC): per image n and channel c, p = softmax over the H·W positions of
// in[n, :, c]; out[n, 2c] = Σ p·x, out[n, 2c + 1] = Σ p·y, with pixel centres x, y in
// (−1, 1) (x across the width). prob [N, H·W, C] is kept for the backward pass. It turns
// "where is the red can" into two numbers, which patch tokens give only at patch
// resolution.
template <class T>
void spatial_softmax_forward(T* out, T* prob, const T* in, int N, int H, int W, int C);
template <class T>
void spatial_softmax_backward(T* din, const T* dout, const T* prob, int N, int H, int W, int C);

// ---- MLP block: out[N,D] = fc2(gelu(fc1(in))) ------------------------------------------
// h [N,F] (fc1 output) and g [N,F] (GELU output) are saved for the backward pass. The
// perturbation site `*.mlp.hidden` is g, right before fc2 (see model/vla.hpp).
template <class T>
struct MlpParams {
  const T *w1, *b1, *w2, *b2;  // w1 [D,F], b1 [F], w2 [F,D], b2 [D]
};
template <class T>
struct MlpGrads {
  T *w1, *b1, *w2, *b2;
};
template <class T>
void mlp_forward(T* out, T* h, T* g, const T* in, const MlpParams<T>& p, int N, int D, int F);
// dscratch [N,F] is overwritten (gradient of h and g in turn).
template <class T>
void mlp_backward(T* din, const MlpGrads<T>& dp, const T* dout, const T* in, const T* h, const T* g,
                  const MlpParams<T>& p, T* dscratch, int N, int D, int F);

}  // namespace qualm::model
