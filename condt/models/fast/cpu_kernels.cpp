// Fused CPU kernels for the train step (condt/models/fast/kernels.py builds and loads this file).
//
// Each one replaces a chain of memory-bound ATen passes whose cost, on the small tensors of the
// paper's configs (B x T x 4h = 64 x 59 x 512), is dominated by going over memory several times:
//
//   dropout(x, seed, thr, scale)     one pass: the keep mask is a hash of (seed, element index),
//                                    so it is never stored; the backward is the same call on the
//                                    gradient (the op is its own adjoint).
//   relu_grad_bias(g, y)             ReLU's backward and the bias gradient (column sums of the
//                                    masked gradient) in one pass.
//   add_dropout_ln(x, y, ...)        the pre-LN block's joint: x_new = x + dropout(y) and
//                                    h = LayerNorm(x_new) in one pass over each row, and its
//                                    backward in one more (LayerNorm's, the residual's and the
//                                    dropout's gradients together).
//   causal_attention(q, k, v, offset)
//                                    inference attention, softmax(q kᵀ/√d) v with query i at
//                                    position offset + i seeing keys 0..offset + i, fp32: each
//                                    query row on its own, in one fixed order, so a row's bits do
//                                    not depend on how many rows, keys past its own or threads
//                                    share the call (the evaluation's caches rely on that).
//
// The mask: element i is kept when the top 16 bits of SplitMix64's output function applied to
// seed + (i + 1) * golden-ratio constant (Steele, Lea & Flood, OOPSLA 2014) are >= thr, i.e.
// with probability 1 - thr / 65536: the same effective rate as condt.models.fast.dropout.keep_mask.
// A hash of the index, not a stream: any thread can compute any element's mask, and the
// backward recomputes it instead of storing it.
//
// Only contiguous float32 / bfloat16 tensors reach these kernels (each op checks); they run
// on ATen's intra-op thread pool, so torch.set_num_threads (the sweep's pinning) applies.

#include <ATen/Parallel.h>
#include <ATen/core/Tensor.h>
#include <ATen/ops/empty.h>
#include <ATen/ops/empty_like.h>
#include <c10/util/BFloat16.h>
#include <torch/library.h>

#if defined(__AVX2__) && defined(__FMA__)
#include <immintrin.h>
#endif
#include <algorithm>
#include <cmath>
#include <cstdint>
#include <optional>
#include <cstring>
#include <vector>

namespace {

constexpr uint64_t kGolden = 0x9E3779B97F4A7C15ULL;

inline uint64_t mix64(uint64_t z) {
  z = (z ^ (z >> 30)) * 0xBF58476D1CE4E5B9ULL;
  z = (z ^ (z >> 27)) * 0x94D049BB133111EBULL;
  return z ^ (z >> 31);
}

inline float bf16_to_float(uint16_t b) {
  uint32_t u = static_cast<uint32_t>(b) << 16;
  float f;
  std::memcpy(&f, &u, 4);
  return f;
}

inline uint16_t float_to_bf16(float f) {  // round to nearest even (as c10::BFloat16)
  uint32_t u;
  std::memcpy(&u, &f, 4);
  u += 0x7FFFu + ((u >> 16) & 1u);
  return static_cast<uint16_t>(u >> 16);
}

template <typename T> struct Io;
template <> struct Io<float> {
  static inline float load(const float* p, int64_t i) { return p[i]; }
  static inline void store(float* p, int64_t i, float v) { p[i] = v; }
};
template <> struct Io<uint16_t> {
  static inline float load(const uint16_t* p, int64_t i) { return bf16_to_float(p[i]); }
  static inline void store(uint16_t* p, int64_t i, float v) { p[i] = float_to_bf16(v); }
};

template <typename T> const T* cptr(const at::Tensor& t) { return reinterpret_cast<const T*>(t.const_data_ptr()); }
template <typename T> T* mptr(at::Tensor& t) { return reinterpret_cast<T*>(t.mutable_data_ptr()); }

// f(T{}) with T the storage type of t's dtype (float, or uint16_t for bfloat16's bits).
template <typename F> void by_dtype(const at::Tensor& t, const char* op, F&& f) {
  if (t.scalar_type() == at::kFloat) {
    f(float{});
  } else if (t.scalar_type() == at::kBFloat16) {
    f(uint16_t{});
  } else {
    TORCH_CHECK(false, "condt ", op, ": float32 or bfloat16 only, got ", t.scalar_type());
  }
}

void check_like(const at::Tensor& t, const at::Tensor& like, const char* op, const char* name) {
  TORCH_CHECK(t.is_contiguous() && t.sizes() == like.sizes() && t.scalar_type() == like.scalar_type(),
              "condt ", op, ": ", name, " must be contiguous, of the same shape and dtype as its partner");
}

// The inner loops are functions of their own with restrict pointers and by-value scalars: inside
// the parallel_for lambda, values captured by reference may alias the stores, and gcc then does
// not vectorize.
// keep[i] = scale if element i is kept, else 0: one 64-bit hash of (seed, i) per element, and
// element i is kept when its top 16 bits >= thr, i.e. with probability 1 - thr / 65536.
inline void row_keep(float* __restrict__ keep, int64_t i0, int64_t n, uint64_t seed, uint32_t thr, float scale) {
  for (int64_t d = 0; d < n; ++d) {
    const uint32_t bits = static_cast<uint32_t>(mix64(seed + static_cast<uint64_t>(i0 + d + 1) * kGolden) >> 48);
    keep[d] = bits >= thr ? scale : 0.0f;
  }
}

template <typename T>
void mask_row(const T* __restrict__ x, T* __restrict__ out, const float* __restrict__ keep, int64_t m) {
  for (int64_t j = 0; j < m; ++j) Io<T>::store(out, j, Io<T>::load(x, j) * keep[j]);
}

template <typename T>
void relu_row(const T* __restrict__ g, const T* __restrict__ y, T* __restrict__ gx, float* __restrict__ acc,
              int64_t n) {
  for (int64_t c = 0; c < n; ++c) {
    const float v = Io<T>::load(y, c) > 0.0f ? Io<T>::load(g, c) : 0.0f;
    Io<T>::store(gx, c, v);
    acc[c] += v;
  }
}

inline void add_row(float* __restrict__ acc, const float* __restrict__ x, int64_t n) {
  for (int64_t c = 0; c < n; ++c) acc[c] += x[c];
}

// Column sums over blocks of `block` rows: body(r0, r1, acc) adds rows [r0, r1) into acc (width
// floats, zeroed). Threads take whole blocks; the blocks' sums are then added in block order, so
// `out` is the same bits for any thread count.
template <typename F>
void blocked_column_sums(int64_t rows, int64_t block, int64_t width, float* out, const F& body) {
  const int64_t nblocks = (rows + block - 1) / block;
  std::vector<float> partial(static_cast<size_t>(nblocks * width), 0.0f);
  at::parallel_for(0, nblocks, 1, [&](int64_t begin, int64_t end) {
    for (int64_t blk = begin; blk < end; ++blk)
      body(blk * block, std::min(rows, (blk + 1) * block), partial.data() + blk * width);
  });
  for (int64_t c = 0; c < width; ++c) out[c] = 0.0f;
  for (int64_t blk = 0; blk < nblocks; ++blk) add_row(out, partial.data() + blk * width, width);
}

constexpr int64_t kBlock = 512;  // elements per inner block (their keep factors live on the stack)

template <typename T>
void dropout_impl(const T* x, T* out, int64_t n, uint64_t seed, uint32_t thr, float scale) {
  at::parallel_for(0, n, 16384, [&](int64_t begin, int64_t end) {
    float keep[kBlock];
    for (int64_t b = begin; b < end; b += kBlock) {
      const int64_t m = std::min(end - b, kBlock);
      row_keep(keep, b, m, seed, thr, scale);
      mask_row<T>(x + b, out + b, keep, m);
    }
  });
}

at::Tensor dropout(const at::Tensor& x, int64_t seed, int64_t thr, double scale) {
  TORCH_CHECK(x.is_contiguous(), "condt dropout kernel: x must be contiguous");
  TORCH_CHECK(thr >= 0 && thr <= 65536, "condt dropout kernel: threshold out of range");
  auto out = at::empty_like(x);
  by_dtype(x, "dropout", [&](auto tag) {
    using T = decltype(tag);
    dropout_impl<T>(cptr<T>(x), mptr<T>(out), x.numel(), static_cast<uint64_t>(seed), thr,
                    static_cast<float>(scale));
  });
  return out;
}

// g, y: (rows, cols) row-major; gx = g where y > 0 else 0; gb[c] = sum_r gx[r, c] in fp32, over
// blocks of 32 rows (`blocked_column_sums`: a contiguous stream per thread, thread-count invariant).
std::tuple<at::Tensor, at::Tensor> relu_grad_bias(const at::Tensor& g, const at::Tensor& y) {
  check_like(y, g, "relu_grad_bias", "y");
  TORCH_CHECK(g.is_contiguous(), "condt relu_grad_bias: g must be contiguous");
  const int64_t cols = g.size(-1), rows = cols ? g.numel() / cols : 0;
  auto gx = at::empty_like(g);
  auto gb = at::empty({cols}, g.options().dtype(at::kFloat));
  by_dtype(g, "relu_grad_bias", [&](auto tag) {
    using T = decltype(tag);
    const T *gp = cptr<T>(g), *yp = cptr<T>(y);
    T* xp = mptr<T>(gx);
    blocked_column_sums(rows, 32, cols, mptr<float>(gb), [&](int64_t r0, int64_t r1, float* acc) {
      for (int64_t r = r0; r < r1; ++r) relu_row<T>(gp + r * cols, yp + r * cols, xp + r * cols, acc, cols);
    });
  });
  return {gx, gb};
}

// -- residual add + dropout + LayerNorm --------------------------------------------------------
// Forward, per row of D: x_new = x + drop(y) (x optional: then x_new = drop(y)), rounded to T and
// stored; h = LayerNorm(x_new) * gamma + beta, with mean and rstd (fp32) kept for the backward.
// The mask is `row_keep`'s, so a row's elements are dropped exactly as `dropout` would drop them.
// Backward: g_x = g_xnew + LN'(g_h); g_y = drop(g_x); g_gamma, g_beta: column sums of
// g_h * xhat and g_h (`blocked_column_sums`, thread-count invariant).

template <typename T>
void ln_fwd_row(const T* __restrict__ x, const T* __restrict__ y, const float* __restrict__ keep,
                const float* __restrict__ gamma, const float* __restrict__ beta, T* __restrict__ xn,
                T* __restrict__ h, float* __restrict__ tmp, int64_t D, float eps, float* mean_out,
                float* rstd_out) {
  float sum = 0.0f;
  for (int64_t d = 0; d < D; ++d) {
    const float v = (x ? Io<T>::load(x, d) : 0.0f) + Io<T>::load(y, d) * keep[d];
    Io<T>::store(xn, d, v);
    tmp[d] = Io<T>::load(xn, d);  // the stored (rounded) value: what the backward will see
    sum += tmp[d];
  }
  const float mean = sum / static_cast<float>(D);
  float var = 0.0f;
  for (int64_t d = 0; d < D; ++d) var += (tmp[d] - mean) * (tmp[d] - mean);
  const float rstd = 1.0f / std::sqrt(var / static_cast<float>(D) + eps);
  for (int64_t d = 0; d < D; ++d) Io<T>::store(h, d, (tmp[d] - mean) * rstd * gamma[d] + beta[d]);
  *mean_out = mean;
  *rstd_out = rstd;
}

template <typename T>
void ln_bwd_row(const T* __restrict__ gxn, const T* __restrict__ gh, const T* __restrict__ xn,
                const float* __restrict__ keep, const float* __restrict__ gamma, float mean, float rstd,
                T* __restrict__ gx, T* __restrict__ gy, float* __restrict__ ggamma, float* __restrict__ gbeta,
                float* __restrict__ xhat, float* __restrict__ dxhat, int64_t D) {
  float a = 0.0f, b = 0.0f;
  for (int64_t d = 0; d < D; ++d) {
    const float g = Io<T>::load(gh, d);
    xhat[d] = (Io<T>::load(xn, d) - mean) * rstd;
    dxhat[d] = g * gamma[d];
    a += dxhat[d];
    b += dxhat[d] * xhat[d];
    ggamma[d] += g * xhat[d];
    gbeta[d] += g;
  }
  a /= static_cast<float>(D);
  b /= static_cast<float>(D);
  for (int64_t d = 0; d < D; ++d) {
    const float v = (gxn ? Io<T>::load(gxn, d) : 0.0f) + rstd * (dxhat[d] - a - xhat[d] * b);
    if (gx) Io<T>::store(gx, d, v);
    Io<T>::store(gy, d, v * keep[d]);
  }
}

constexpr int64_t kLnRows = 16;

template <typename T>
void ln_fwd_impl(const T* x, const T* y, const float* gamma, const float* beta, T* xn, T* h, float* mean,
                 float* rstd, int64_t rows, int64_t D, uint64_t seed, uint32_t thr, float scale, float eps) {
  at::parallel_for(0, rows, kLnRows, [&](int64_t begin, int64_t end) {
    std::vector<float> keep(static_cast<size_t>(D)), tmp(static_cast<size_t>(D));
    for (int64_t r = begin; r < end; ++r) {
      const int64_t o = r * D;
      row_keep(keep.data(), o, D, seed, thr, scale);
      ln_fwd_row<T>(x ? x + o : nullptr, y + o, keep.data(), gamma, beta, xn + o, h + o, tmp.data(), D, eps,
                    mean + r, rstd + r);
    }
  });
}

// g_gamma and g_beta side by side: sums[0:D] and sums[D:2D].
template <typename T>
void ln_bwd_impl(const T* gxn, const T* gh, const T* xn, const float* gamma, const float* mean, const float* rstd,
                 T* gx, T* gy, float* sums, int64_t rows, int64_t D, uint64_t seed, uint32_t thr, float scale) {
  blocked_column_sums(rows, kLnRows, 2 * D, sums, [&](int64_t r0, int64_t r1, float* acc) {
    thread_local std::vector<float> scratch;  // keep, xhat, dxhat: once per thread, not per block
    scratch.resize(static_cast<size_t>(3 * D));
    float *keep = scratch.data(), *xhat = keep + D, *dxhat = xhat + D;
    for (int64_t r = r0; r < r1; ++r) {
      const int64_t o = r * D;
      row_keep(keep, o, D, seed, thr, scale);
      ln_bwd_row<T>(gxn ? gxn + o : nullptr, gh + o, xn + o, keep, gamma, mean[r], rstd[r],
                    gx ? gx + o : nullptr, gy + o, acc, acc + D, xhat, dxhat, D);
    }
  });
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> add_dropout_ln(
    const std::optional<at::Tensor>& x, const at::Tensor& y, int64_t seed, int64_t thr, double scale,
    const at::Tensor& gamma, const at::Tensor& beta, double eps) {
  TORCH_CHECK(y.is_contiguous() && y.dim() >= 1, "condt add_dropout_ln: y must be contiguous");
  if (x) check_like(*x, y, "add_dropout_ln", "x");
  const int64_t D = y.size(-1), rows = D ? y.numel() / D : 0;
  TORCH_CHECK(gamma.scalar_type() == at::kFloat && beta.scalar_type() == at::kFloat && gamma.is_contiguous() &&
                  beta.is_contiguous() && gamma.numel() == D && beta.numel() == D,
              "condt add_dropout_ln: gamma and beta must be contiguous float32 of size ", D);
  auto xn = at::empty_like(y), h = at::empty_like(y);
  auto mean = at::empty({rows}, y.options().dtype(at::kFloat)), rstd = at::empty({rows}, y.options().dtype(at::kFloat));
  by_dtype(y, "add_dropout_ln", [&](auto tag) {
    using T = decltype(tag);
    ln_fwd_impl<T>(x ? cptr<T>(*x) : nullptr, cptr<T>(y), cptr<float>(gamma), cptr<float>(beta), mptr<T>(xn),
                   mptr<T>(h), mptr<float>(mean), mptr<float>(rstd), rows, D, static_cast<uint64_t>(seed), thr,
                   static_cast<float>(scale), static_cast<float>(eps));
  });
  return {xn, h, mean, rstd};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> add_dropout_ln_backward(
    const std::optional<at::Tensor>& g_xn, const at::Tensor& g_h, const at::Tensor& xn, const at::Tensor& mean,
    const at::Tensor& rstd, const at::Tensor& gamma, int64_t seed, int64_t thr, double scale, bool need_gx) {
  check_like(g_h, xn, "add_dropout_ln_backward", "g_h");
  if (g_xn) check_like(*g_xn, xn, "add_dropout_ln_backward", "g_x_new");
  const int64_t D = xn.size(-1), rows = D ? xn.numel() / D : 0;
  auto gy = at::empty_like(xn);
  at::Tensor gx = need_gx ? at::empty_like(xn) : at::Tensor();
  auto sums = at::empty({2, D}, xn.options().dtype(at::kFloat));  // g_gamma, g_beta
  by_dtype(xn, "add_dropout_ln_backward", [&](auto tag) {
    using T = decltype(tag);
    ln_bwd_impl<T>(g_xn ? cptr<T>(*g_xn) : nullptr, cptr<T>(g_h), cptr<T>(xn), cptr<float>(gamma),
                   cptr<float>(mean), cptr<float>(rstd), need_gx ? mptr<T>(gx) : nullptr, mptr<T>(gy),
                   mptr<float>(sums), rows, D, static_cast<uint64_t>(seed), thr, static_cast<float>(scale));
  });
  return {gx, gy, sums[0], sums[1]};
}

// -- inference attention ---------------------------------------------------------------------
// Per query row (n, i), L = offset + i + 1 keys: s_j = (q_i . k_j) / sqrt(D) as D fused
// multiply-adds in order d = 0..D-1 (over kT, the keys transposed, so that the inner loop runs
// along j), p = softmax(s) (max, exp, sum in order j = 0..L-1), y_i = sum_j p_j v_j as fused
// multiply-adds in order j. Nothing a row computes depends on L' > L or on the other rows.

// keys per score tile of `attn_rows`, and the padding of kT's rows: 32 in 512-bit registers
#if defined(__AVX512F__)
constexpr int64_t kKeyTile = 32;
#else
constexpr int64_t kKeyTile = 16;
#endif

#if defined(__AVX2__) && defined(__FMA__)
// exp(x) for x <= 0 (softmax's shifted scores): x = n ln2 + r, |r| <= ln2 / 2, e^r by its degree-6
// Taylor polynomial (Horner, fused multiply-adds; relative error under 2e-7), times 2^n built in
// the exponent bits. Inputs below -87 give 0 (their weight is below float's smallest normal).
inline __m256 exp_neg(__m256 x) {
  const __m256 lo = _mm256_set1_ps(-87.0f);
  const __m256 under = _mm256_cmp_ps(x, lo, _CMP_LT_OQ);
  x = _mm256_max_ps(x, lo);
  const __m256 n = _mm256_round_ps(_mm256_mul_ps(x, _mm256_set1_ps(1.44269504088896341f)),
                                   _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC);
  // r = x - n ln2, ln2 in two parts (Cody-Waite) so that r keeps its bits
  __m256 r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693359375f), x);
  r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.12194440e-4f), r);
  __m256 y = _mm256_set1_ps(1.0f / 720.0f);
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(1.0f / 120.0f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(1.0f / 24.0f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(1.0f / 6.0f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(0.5f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(1.0f));
  y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(1.0f));
  const __m256i e = _mm256_slli_epi32(_mm256_add_epi32(_mm256_cvtps_epi32(n), _mm256_set1_epi32(127)), 23);
  return _mm256_andnot_ps(under, _mm256_mul_ps(y, _mm256_castsi256_ps(e)));
}

// acc[r][h] = sum_t a[r][t] * b[t * ldb + 8h .. 8h + 7] for t = 0..n-1 in order, 4 rows x 16
// columns: the scores (a: query rows over the head's width, b: the keys transposed) and the mix
// (a: weight rows over the keys, b: the values). Eight named accumulators: gcc keeps an array of
// them on the stack at every step.
inline void tile4x16(const float* const a[4], const float* __restrict__ b, int64_t ldb, int64_t n,
                     __m256 acc[4][2]) {
  __m256 c00 = _mm256_setzero_ps(), c01 = c00, c10 = c00, c11 = c00, c20 = c00, c21 = c00, c30 = c00, c31 = c00;
  const float *a0 = a[0], *a1 = a[1], *a2 = a[2], *a3 = a[3];
  for (int64_t t = 0; t < n; ++t, b += ldb) {
    const __m256 b0 = _mm256_loadu_ps(b), b1 = _mm256_loadu_ps(b + 8);
    __m256 w = _mm256_broadcast_ss(a0 + t);
    c00 = _mm256_fmadd_ps(w, b0, c00);
    c01 = _mm256_fmadd_ps(w, b1, c01);
    w = _mm256_broadcast_ss(a1 + t);
    c10 = _mm256_fmadd_ps(w, b0, c10);
    c11 = _mm256_fmadd_ps(w, b1, c11);
    w = _mm256_broadcast_ss(a2 + t);
    c20 = _mm256_fmadd_ps(w, b0, c20);
    c21 = _mm256_fmadd_ps(w, b1, c21);
    w = _mm256_broadcast_ss(a3 + t);
    c30 = _mm256_fmadd_ps(w, b0, c30);
    c31 = _mm256_fmadd_ps(w, b1, c31);
  }
  acc[0][0] = c00, acc[0][1] = c01, acc[1][0] = c10, acc[1][1] = c11;
  acc[2][0] = c20, acc[2][1] = c21, acc[3][0] = c30, acc[3][1] = c31;
}

#if defined(__AVX512F__)
// The same tile 32 columns wide in 512-bit registers, where the CPU has them: every element is
// the same chain of fused multiply-adds in order t as in tile4x16, so its bits are the same;
// twice the columns per load of a[r][t].
inline void tile4x32(const float* const a[4], const float* __restrict__ b, int64_t ldb, int64_t n,
                     __m512 acc[4][2]) {
  __m512 c00 = _mm512_setzero_ps(), c01 = c00, c10 = c00, c11 = c00, c20 = c00, c21 = c00, c30 = c00, c31 = c00;
  const float *a0 = a[0], *a1 = a[1], *a2 = a[2], *a3 = a[3];
  for (int64_t t = 0; t < n; ++t, b += ldb) {
    const __m512 b0 = _mm512_loadu_ps(b), b1 = _mm512_loadu_ps(b + 16);
    __m512 w = _mm512_set1_ps(a0[t]);
    c00 = _mm512_fmadd_ps(w, b0, c00);
    c01 = _mm512_fmadd_ps(w, b1, c01);
    w = _mm512_set1_ps(a1[t]);
    c10 = _mm512_fmadd_ps(w, b0, c10);
    c11 = _mm512_fmadd_ps(w, b1, c11);
    w = _mm512_set1_ps(a2[t]);
    c20 = _mm512_fmadd_ps(w, b0, c20);
    c21 = _mm512_fmadd_ps(w, b1, c21);
    w = _mm512_set1_ps(a3[t]);
    c30 = _mm512_fmadd_ps(w, b0, c30);
    c31 = _mm512_fmadd_ps(w, b1, c31);
  }
  acc[0][0] = c00, acc[0][1] = c01, acc[1][0] = c10, acc[1][1] = c11;
  acc[2][0] = c20, acc[2][1] = c21, acc[3][0] = c30, acc[3][1] = c31;
}
#endif

// dst[d * ldd + j] = src[j * lds + d] for j, d < 8: an 8 x 8 block transposed in registers
inline void transpose8x8(const float* __restrict__ src, int64_t lds, float* __restrict__ dst, int64_t ldd) {
  const __m256 r0 = _mm256_loadu_ps(src), r1 = _mm256_loadu_ps(src + lds),
               r2 = _mm256_loadu_ps(src + 2 * lds), r3 = _mm256_loadu_ps(src + 3 * lds),
               r4 = _mm256_loadu_ps(src + 4 * lds), r5 = _mm256_loadu_ps(src + 5 * lds),
               r6 = _mm256_loadu_ps(src + 6 * lds), r7 = _mm256_loadu_ps(src + 7 * lds);
  const __m256 t0 = _mm256_unpacklo_ps(r0, r1), t1 = _mm256_unpackhi_ps(r0, r1),
               t2 = _mm256_unpacklo_ps(r2, r3), t3 = _mm256_unpackhi_ps(r2, r3),
               t4 = _mm256_unpacklo_ps(r4, r5), t5 = _mm256_unpackhi_ps(r4, r5),
               t6 = _mm256_unpacklo_ps(r6, r7), t7 = _mm256_unpackhi_ps(r6, r7);
  const __m256 u0 = _mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(1, 0, 1, 0)),
               u1 = _mm256_shuffle_ps(t0, t2, _MM_SHUFFLE(3, 2, 3, 2)),
               u2 = _mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(1, 0, 1, 0)),
               u3 = _mm256_shuffle_ps(t1, t3, _MM_SHUFFLE(3, 2, 3, 2)),
               u4 = _mm256_shuffle_ps(t4, t6, _MM_SHUFFLE(1, 0, 1, 0)),
               u5 = _mm256_shuffle_ps(t4, t6, _MM_SHUFFLE(3, 2, 3, 2)),
               u6 = _mm256_shuffle_ps(t5, t7, _MM_SHUFFLE(1, 0, 1, 0)),
               u7 = _mm256_shuffle_ps(t5, t7, _MM_SHUFFLE(3, 2, 3, 2));
  _mm256_storeu_ps(dst, _mm256_permute2f128_ps(u0, u4, 0x20));
  _mm256_storeu_ps(dst + ldd, _mm256_permute2f128_ps(u1, u5, 0x20));
  _mm256_storeu_ps(dst + 2 * ldd, _mm256_permute2f128_ps(u2, u6, 0x20));
  _mm256_storeu_ps(dst + 3 * ldd, _mm256_permute2f128_ps(u3, u7, 0x20));
  _mm256_storeu_ps(dst + 4 * ldd, _mm256_permute2f128_ps(u0, u4, 0x31));
  _mm256_storeu_ps(dst + 5 * ldd, _mm256_permute2f128_ps(u1, u5, 0x31));
  _mm256_storeu_ps(dst + 6 * ldd, _mm256_permute2f128_ps(u2, u6, 0x31));
  _mm256_storeu_ps(dst + 7 * ldd, _mm256_permute2f128_ps(u3, u7, 0x31));
}

// Up to 4 query rows r0..r0+nr-1 of one item (their key counts L_r = L0 + r, kt: D x ldk,
// ldk a multiple of 16, zero past the keys): y_r = softmax(s_r) v. Scores in tiles of the rows x
// 16 keys, s_rj = sum_d q_rd kT_dj in order d; a row's keys past its own are -inf, so its
// weights there are 0 and the mix adds exact zeros: nothing depends on the tile's other rows.
void attn_rows(const float* __restrict__ q, int64_t sq, const float* __restrict__ kt, int64_t ldk,
               const float* __restrict__ v, int64_t sv, int64_t D, int64_t L0, int nr, float alpha,
               float* __restrict__ s, int64_t lds, float* __restrict__ y, int64_t sy) {
  const int64_t Lmax = L0 + nr - 1, nk = (Lmax + kKeyTile - 1) / kKeyTile * kKeyTile;
  const float* qr[4];
  for (int r = 0; r < 4; ++r) qr[r] = q + std::min(r, nr - 1) * sq;  // a short tile repeats its last row
  for (int64_t j0 = 0; j0 < nk; j0 += kKeyTile) {
#if defined(__AVX512F__)
    __m512 acc[4][2];
    tile4x32(qr, kt + j0, ldk, D, acc);
    const __m512 al = _mm512_set1_ps(alpha);
    for (int r = 0; r < nr; ++r) {
      _mm512_storeu_ps(s + r * lds + j0, _mm512_mul_ps(acc[r][0], al));
      _mm512_storeu_ps(s + r * lds + j0 + 16, _mm512_mul_ps(acc[r][1], al));
    }
#else
    __m256 acc[4][2];
    tile4x16(qr, kt + j0, ldk, D, acc);
    const __m256 al = _mm256_set1_ps(alpha);
    for (int r = 0; r < nr; ++r) {
      _mm256_storeu_ps(s + r * lds + j0, _mm256_mul_ps(acc[r][0], al));
      _mm256_storeu_ps(s + r * lds + j0 + 8, _mm256_mul_ps(acc[r][1], al));
    }
#endif
  }
  for (int r = 0; r < nr; ++r) {  // softmax per row over its own keys; weights past them 0
    float* sr = s + r * lds;
    const int64_t L = L0 + r, nv = (L + 7) / 8;
    for (int64_t j = L; j < nk; ++j) sr[j] = -INFINITY;
    __m256 mv = _mm256_set1_ps(-INFINITY);
    for (int64_t b = 0; b < nv; ++b) mv = _mm256_max_ps(mv, _mm256_loadu_ps(sr + b * 8));
    float mx[8];
    _mm256_storeu_ps(mx, mv);
    float m = mx[0];
    for (int i = 1; i < 8; ++i) m = std::max(m, mx[i]);
    const __m256 mb = _mm256_set1_ps(m);
    __m256 sumv = _mm256_setzero_ps();
    for (int64_t b = 0; b < nv; ++b) {
      const __m256 e = exp_neg(_mm256_sub_ps(_mm256_loadu_ps(sr + b * 8), mb));
      _mm256_storeu_ps(sr + b * 8, e);
      sumv = _mm256_add_ps(sumv, e);
    }
    float sm[8];
    _mm256_storeu_ps(sm, sumv);
    const __m256 inv = _mm256_set1_ps(1.0f / (((sm[0] + sm[1]) + (sm[2] + sm[3])) + ((sm[4] + sm[5]) + (sm[6] + sm[7]))));
    for (int64_t b = 0; b < nv; ++b) _mm256_storeu_ps(sr + b * 8, _mm256_mul_ps(_mm256_loadu_ps(sr + b * 8), inv));
    for (int64_t j = L; j < nk; ++j) sr[j] = 0.0f;  // the mix reads the tile's Lmax keys
  }
  // y_r = sum_j p_rj v_j in order j, 16 columns at a time for the 4 rows
  const float* pr[4];
  for (int r = 0; r < 4; ++r) pr[r] = s + std::min(r, nr - 1) * lds;
  int64_t d0 = 0;
#if defined(__AVX512F__)
  for (; d0 + 32 <= D; d0 += 32) {
    __m512 out[4][2];
    tile4x32(pr, v + d0, sv, Lmax, out);
    for (int r = 0; r < nr; ++r) {
      _mm512_storeu_ps(y + r * sy + d0, out[r][0]);
      _mm512_storeu_ps(y + r * sy + d0 + 16, out[r][1]);
    }
  }
#endif
  for (; d0 + 16 <= D; d0 += 16) {
    __m256 out[4][2];
    tile4x16(pr, v + d0, sv, Lmax, out);
    for (int r = 0; r < nr; ++r) {
      _mm256_storeu_ps(y + r * sy + d0, out[r][0]);
      _mm256_storeu_ps(y + r * sy + d0 + 8, out[r][1]);
    }
  }
  for (; d0 < D; ++d0) {  // a head width that is not a multiple of 16
    for (int r = 0; r < nr; ++r) {
      float o = 0.0f;
      for (int64_t j = 0; j < Lmax; ++j) o = std::fma(pr[r][j], v[j * sv + d0], o);
      y[r * sy + d0] = o;
    }
  }
}
#else
void attn_rows(const float* __restrict__ q, int64_t sq, const float* __restrict__ kt, int64_t ldk,
               const float* __restrict__ v, int64_t sv, int64_t D, int64_t L0, int nr, float alpha,
               float* __restrict__ s, int64_t lds, float* __restrict__ y, int64_t sy) {
  for (int r = 0; r < nr; ++r) {
    const float* qr = q + r * sq;
    float* sr = s + r * lds;
    float* yr = y + r * sy;
    const int64_t L = L0 + r;
    for (int64_t j = 0; j < L; ++j) sr[j] = 0.0f;
    for (int64_t d = 0; d < D; ++d) {
      const float qd = qr[d];
      const float* __restrict__ kr = kt + d * ldk;
      for (int64_t j = 0; j < L; ++j) sr[j] = std::fma(qd, kr[j], sr[j]);
    }
    float m = -INFINITY;
    for (int64_t j = 0; j < L; ++j) {
      sr[j] *= alpha;
      m = std::max(m, sr[j]);
    }
    float sum = 0.0f;
    for (int64_t j = 0; j < L; ++j) {
      sr[j] = std::exp(sr[j] - m);
      sum += sr[j];
    }
    const float inv = 1.0f / sum;
    for (int64_t d = 0; d < D; ++d) yr[d] = 0.0f;
    for (int64_t j = 0; j < L; ++j) {
      const float w = sr[j] * inv;
      const float* __restrict__ vr = v + j * sv;
      for (int64_t d = 0; d < D; ++d) yr[d] = std::fma(w, vr[d], yr[d]);
    }
  }
}
#endif

// kt[d * ldk + j] = k[j * sk + d] for j < keys, d < D (a copy: the bits do not change); by 8 x 8
// blocks in registers where the CPU has AVX2, the edges one by one
void transpose_keys(const float* __restrict__ k, int64_t sk, int64_t keys, int64_t D, float* __restrict__ kt,
                    int64_t ldk) {
  int64_t j0 = 0;
#if defined(__AVX2__) && defined(__FMA__)
  for (; j0 + 8 <= keys; j0 += 8) {
    int64_t d0 = 0;
    for (; d0 + 8 <= D; d0 += 8) transpose8x8(k + j0 * sk + d0, sk, kt + d0 * ldk + j0, ldk);
    for (int64_t j = j0; j < j0 + 8; ++j)
      for (int64_t d = d0; d < D; ++d) kt[d * ldk + j] = k[j * sk + d];
  }
#endif
  for (int64_t j = j0; j < keys; ++j)
    for (int64_t d = 0; d < D; ++d) kt[d * ldk + j] = k[j * sk + d];
}

at::Tensor causal_attention(const at::Tensor& q, const at::Tensor& k, const at::Tensor& v, int64_t offset) {
  TORCH_CHECK(q.dim() == 3 && k.dim() == 3 && v.dim() == 3, "condt causal_attention: q, k, v must be (N, T, D)");
  TORCH_CHECK(q.scalar_type() == at::kFloat && k.scalar_type() == at::kFloat && v.scalar_type() == at::kFloat,
              "condt causal_attention: float32 only");
  const int64_t N = q.size(0), Tq = q.size(1), D = q.size(2), T = k.size(1);
  TORCH_CHECK(k.size(0) == N && v.size(0) == N && k.size(2) == D && v.size(2) == D && v.size(1) == T,
              "condt causal_attention: q (N, Tq, D), k and v (N, T, D)");
  TORCH_CHECK(q.stride(2) == 1 && k.stride(2) == 1 && v.stride(2) == 1,
              "condt causal_attention: the last dim of q, k, v must be contiguous");
  TORCH_CHECK(offset >= 0 && offset + Tq <= T, "condt causal_attention: query positions past the keys");
  auto y = at::empty({N, Tq, D}, q.options());
  const float* qp = cptr<float>(q);
  const float* kp = cptr<float>(k);
  const float* vp = cptr<float>(v);
  float* yp = mptr<float>(y);
  const int64_t sq0 = q.stride(0), sq1 = q.stride(1), sk0 = k.stride(0), sk1 = k.stride(1);
  const int64_t sv0 = v.stride(0), sv1 = v.stride(1);
  const int64_t keys = offset + Tq;  // the last query sees keys 0..keys-1
  const int64_t ldk = (keys + kKeyTile - 1) / kKeyTile * kKeyTile;
  const float alpha = 1.0f / std::sqrt(static_cast<float>(D));
  at::parallel_for(0, N, 1, [&](int64_t n0, int64_t n1) {
    std::vector<float> kt(static_cast<size_t>(D * ldk), 0.0f), s(static_cast<size_t>(4 * ldk));
    for (int64_t n = n0; n < n1; ++n) {
      const float* kn = kp + n * sk0;
      transpose_keys(kn, sk1, keys, D, kt.data(), ldk);
      for (int64_t i = 0; i < Tq; i += 4)
        attn_rows(qp + n * sq0 + i * sq1, sq1, kt.data(), ldk, vp + n * sv0, sv1, D, offset + i + 1,
                  static_cast<int>(std::min<int64_t>(4, Tq - i)), alpha, s.data(), ldk,
                  yp + (n * Tq + i) * D, D);
    }
  });
  return y;
}

}  // namespace

TORCH_LIBRARY(condt_cpu, m) {
  m.def("dropout(Tensor x, int seed, int thr, float scale) -> Tensor");
  m.def("relu_grad_bias(Tensor g, Tensor y) -> (Tensor, Tensor)");
  m.def("add_dropout_ln(Tensor? x, Tensor y, int seed, int thr, float scale, Tensor gamma, Tensor beta, "
        "float eps) -> (Tensor, Tensor, Tensor, Tensor)");
  m.def("add_dropout_ln_backward(Tensor? g_x_new, Tensor g_h, Tensor x_new, Tensor mean, Tensor rstd, "
        "Tensor gamma, int seed, int thr, float scale, bool need_gx) -> (Tensor, Tensor, Tensor, Tensor)");
  m.def("causal_attention(Tensor q, Tensor k, Tensor v, int offset) -> Tensor");
}

TORCH_LIBRARY_IMPL(condt_cpu, CPU, m) {
  m.impl("dropout", &dropout);
  m.impl("relu_grad_bias", &relu_grad_bias);
  m.impl("add_dropout_ln", &add_dropout_ln);
  m.impl("add_dropout_ln_backward", &add_dropout_ln_backward);
  m.impl("causal_attention", &causal_attention);
}
