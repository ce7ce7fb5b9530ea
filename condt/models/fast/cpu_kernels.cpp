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

}  // namespace

TORCH_LIBRARY(condt_cpu, m) {
  m.def("dropout(Tensor x, int seed, int thr, float scale) -> Tensor");
  m.def("relu_grad_bias(Tensor g, Tensor y) -> (Tensor, Tensor)");
  m.def("add_dropout_ln(Tensor? x, Tensor y, int seed, int thr, float scale, Tensor gamma, Tensor beta, "
        "float eps) -> (Tensor, Tensor, Tensor, Tensor)");
  m.def("add_dropout_ln_backward(Tensor? g_x_new, Tensor g_h, Tensor x_new, Tensor mean, Tensor rstd, "
        "Tensor gamma, int seed, int thr, float scale, bool need_gx) -> (Tensor, Tensor, Tensor, Tensor)");
}

TORCH_LIBRARY_IMPL(condt_cpu, CPU, m) {
  m.impl("dropout", &dropout);
  m.impl("relu_grad_bias", &relu_grad_bias);
  m.impl("add_dropout_ln", &add_dropout_ln);
  m.impl("add_dropout_ln_backward", &add_dropout_ln_backward);
}
