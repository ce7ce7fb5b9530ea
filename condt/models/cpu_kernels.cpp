// Fused CPU kernels for the train step (condt/models/kernels.py builds and loads this file).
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
// with probability 1 - thr / 65536: the same effective rate as condt.models.dropout.keep_mask.
// A hash of the index, not a stream: any thread can compute any element's mask, and the
// backward recomputes it instead of storing it.
//
// Only contiguous float32 / bfloat16 tensors reach these kernels (kernels.py checks); they run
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
  const int64_t n = x.numel();
  const uint64_t s = static_cast<uint64_t>(seed);
  if (x.scalar_type() == at::kFloat) {
    dropout_impl<float>(x.const_data_ptr<float>(), out.mutable_data_ptr<float>(), n, s, thr, scale);
  } else if (x.scalar_type() == at::kBFloat16) {
    dropout_impl<uint16_t>(reinterpret_cast<const uint16_t*>(x.const_data_ptr<at::BFloat16>()),
                           reinterpret_cast<uint16_t*>(out.mutable_data_ptr<at::BFloat16>()), n, s, thr,
                           static_cast<float>(scale));
  } else {
    TORCH_CHECK(false, "condt dropout kernel: float32 or bfloat16 only, got ", x.scalar_type());
  }
  return out;
}

// g, y: (rows, cols) row-major; gx = g where y > 0 else 0; gb[c] = sum_r gx[r, c] in fp32.
// Threads take blocks of kRows rows (a contiguous stream each); every block writes its own
// partial sums, added up in block order afterwards, so gb is the same for any thread count.
template <typename T>
void relu_grad_bias_impl(const T* __restrict__ g, const T* __restrict__ y, T* __restrict__ gx,
                         float* __restrict__ gb, int64_t rows, int64_t cols) {
  constexpr int64_t kRows = 32;
  const int64_t nblocks = (rows + kRows - 1) / kRows;
  std::vector<float> partial(static_cast<size_t>(nblocks * cols), 0.0f);
  at::parallel_for(0, nblocks, 1, [&](int64_t begin, int64_t end) {
    for (int64_t blk = begin; blk < end; ++blk) {
      float* acc = partial.data() + blk * cols;
      const int64_t r1 = std::min(rows, (blk + 1) * kRows);
      for (int64_t r = blk * kRows; r < r1; ++r) relu_row<T>(g + r * cols, y + r * cols, gx + r * cols, acc, cols);
    }
  });
  for (int64_t c = 0; c < cols; ++c) gb[c] = 0.0f;
  for (int64_t blk = 0; blk < nblocks; ++blk) add_row(gb, partial.data() + blk * cols, cols);
}

std::tuple<at::Tensor, at::Tensor> relu_grad_bias(const at::Tensor& g, const at::Tensor& y) {
  TORCH_CHECK(g.is_contiguous() && y.is_contiguous(), "condt relu_grad_bias: contiguous inputs only");
  TORCH_CHECK(g.sizes() == y.sizes() && g.scalar_type() == y.scalar_type(),
              "condt relu_grad_bias: g and y must have the same shape and dtype");
  const int64_t cols = g.size(-1), rows = cols ? g.numel() / cols : 0;
  auto gx = at::empty_like(g);
  auto gb = at::empty({cols}, g.options().dtype(at::kFloat));
  if (g.scalar_type() == at::kFloat) {
    relu_grad_bias_impl<float>(g.const_data_ptr<float>(), y.const_data_ptr<float>(),
                               gx.mutable_data_ptr<float>(), gb.mutable_data_ptr<float>(), rows, cols);
  } else if (g.scalar_type() == at::kBFloat16) {
    relu_grad_bias_impl<uint16_t>(reinterpret_cast<const uint16_t*>(g.const_data_ptr<at::BFloat16>()),
                                  reinterpret_cast<const uint16_t*>(y.const_data_ptr<at::BFloat16>()),
                                  reinterpret_cast<uint16_t*>(gx.mutable_data_ptr<at::BFloat16>()),
                                  gb.mutable_data_ptr<float>(), rows, cols);
  } else {
    TORCH_CHECK(false, "condt relu_grad_bias: float32 or bfloat16 only, got ", g.scalar_type());
  }
  return {gx, gb};
}

// -- residual add + dropout + LayerNorm --------------------------------------------------------
// Forward, per row of D: x_new = x + drop(y) (x optional: then x_new = drop(y)), rounded to T and
// stored; h = LayerNorm(x_new) * gamma + beta, with mean and rstd (fp32) kept for the backward.
// The mask is `row_keep`'s, so a row's elements are dropped exactly as `dropout` would drop them.
// Backward: g_x = g_xnew + LN'(g_h); g_y = drop(g_x); g_gamma, g_beta: column sums of
// g_h * xhat and g_h, summed per block of rows and then in block order (thread-count invariant).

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

template <typename T>
void ln_bwd_impl(const T* gxn, const T* gh, const T* xn, const float* gamma, const float* mean, const float* rstd,
                 T* gx, T* gy, float* ggamma, float* gbeta, int64_t rows, int64_t D, uint64_t seed, uint32_t thr,
                 float scale) {
  const int64_t nblocks = (rows + kLnRows - 1) / kLnRows;
  std::vector<float> partial(static_cast<size_t>(2 * nblocks * D), 0.0f);
  at::parallel_for(0, nblocks, 1, [&](int64_t begin, int64_t end) {
    std::vector<float> keep(static_cast<size_t>(D)), xhat(static_cast<size_t>(D)), dxhat(static_cast<size_t>(D));
    for (int64_t blk = begin; blk < end; ++blk) {
      float* pg = partial.data() + 2 * blk * D;
      float* pb = pg + D;
      const int64_t r1 = std::min(rows, (blk + 1) * kLnRows);
      for (int64_t r = blk * kLnRows; r < r1; ++r) {
        const int64_t o = r * D;
        row_keep(keep.data(), o, D, seed, thr, scale);
        ln_bwd_row<T>(gxn ? gxn + o : nullptr, gh + o, xn + o, keep.data(), gamma, mean[r], rstd[r],
                      gx ? gx + o : nullptr, gy + o, pg, pb, xhat.data(), dxhat.data(), D);
      }
    }
  });
  for (int64_t d = 0; d < D; ++d) ggamma[d] = gbeta[d] = 0.0f;
  for (int64_t blk = 0; blk < nblocks; ++blk) {
    add_row(ggamma, partial.data() + 2 * blk * D, D);
    add_row(gbeta, partial.data() + 2 * blk * D + D, D);
  }
}

template <typename T> const T* cptr(const at::Tensor& t) { return reinterpret_cast<const T*>(t.const_data_ptr()); }
template <typename T> T* mptr(at::Tensor& t) { return reinterpret_cast<T*>(t.mutable_data_ptr()); }

void check_stream(const at::Tensor& t, const at::Tensor& like, const char* name) {
  TORCH_CHECK(t.is_contiguous() && t.sizes() == like.sizes() && t.scalar_type() == like.scalar_type(),
              "condt add_dropout_ln: ", name, " must be contiguous, of y's shape and dtype");
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> add_dropout_ln(
    const std::optional<at::Tensor>& x, const at::Tensor& y, int64_t seed, int64_t thr, double scale,
    const at::Tensor& gamma, const at::Tensor& beta, double eps) {
  TORCH_CHECK(y.is_contiguous() && y.dim() >= 1, "condt add_dropout_ln: y must be contiguous");
  if (x) check_stream(*x, y, "x");
  const int64_t D = y.size(-1), rows = D ? y.numel() / D : 0;
  TORCH_CHECK(gamma.scalar_type() == at::kFloat && beta.scalar_type() == at::kFloat && gamma.is_contiguous() &&
                  beta.is_contiguous() && gamma.numel() == D && beta.numel() == D,
              "condt add_dropout_ln: gamma and beta must be contiguous float32 of size ", D);
  auto xn = at::empty_like(y), h = at::empty_like(y);
  auto mean = at::empty({rows}, y.options().dtype(at::kFloat)), rstd = at::empty({rows}, y.options().dtype(at::kFloat));
  const uint64_t s = static_cast<uint64_t>(seed);
  if (y.scalar_type() == at::kFloat) {
    ln_fwd_impl<float>(x ? cptr<float>(*x) : nullptr, cptr<float>(y), cptr<float>(gamma), cptr<float>(beta),
                       mptr<float>(xn), mptr<float>(h), mptr<float>(mean), mptr<float>(rstd), rows, D, s, thr,
                       scale, eps);
  } else if (y.scalar_type() == at::kBFloat16) {
    ln_fwd_impl<uint16_t>(x ? cptr<uint16_t>(*x) : nullptr, cptr<uint16_t>(y), cptr<float>(gamma),
                          cptr<float>(beta), mptr<uint16_t>(xn), mptr<uint16_t>(h), mptr<float>(mean),
                          mptr<float>(rstd), rows, D, s, thr, scale, eps);
  } else {
    TORCH_CHECK(false, "condt add_dropout_ln: float32 or bfloat16 only, got ", y.scalar_type());
  }
  return {xn, h, mean, rstd};
}

std::tuple<at::Tensor, at::Tensor, at::Tensor, at::Tensor> add_dropout_ln_backward(
    const std::optional<at::Tensor>& g_xn, const at::Tensor& g_h, const at::Tensor& xn, const at::Tensor& mean,
    const at::Tensor& rstd, const at::Tensor& gamma, int64_t seed, int64_t thr, double scale, bool need_gx) {
  check_stream(g_h, xn, "g_h");
  if (g_xn) check_stream(*g_xn, xn, "g_x_new");
  const int64_t D = xn.size(-1), rows = D ? xn.numel() / D : 0;
  auto gy = at::empty_like(xn);
  at::Tensor gx = need_gx ? at::empty_like(xn) : at::Tensor();
  auto gg = at::empty({D}, xn.options().dtype(at::kFloat)), gb = at::empty({D}, xn.options().dtype(at::kFloat));
  const uint64_t s = static_cast<uint64_t>(seed);
  if (xn.scalar_type() == at::kFloat) {
    ln_bwd_impl<float>(g_xn ? cptr<float>(*g_xn) : nullptr, cptr<float>(g_h), cptr<float>(xn), cptr<float>(gamma),
                       cptr<float>(mean), cptr<float>(rstd), need_gx ? mptr<float>(gx) : nullptr, mptr<float>(gy),
                       mptr<float>(gg), mptr<float>(gb), rows, D, s, thr, scale);
  } else {
    ln_bwd_impl<uint16_t>(g_xn ? cptr<uint16_t>(*g_xn) : nullptr, cptr<uint16_t>(g_h), cptr<uint16_t>(xn),
                          cptr<float>(gamma), cptr<float>(mean), cptr<float>(rstd),
                          need_gx ? mptr<uint16_t>(gx) : nullptr, mptr<uint16_t>(gy), mptr<float>(gg),
                          mptr<float>(gb), rows, D, s, thr, scale);
  }
  return {gx, gy, gg, gb};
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
