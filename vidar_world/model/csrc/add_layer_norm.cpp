// LayerNorm of a residual sum in one pass over memory: y = LN(x + r) * gamma + beta.
//
// The post-norm layers of the encoder and decoder end every sub-layer with LN(q + f(q)) on
// [B, 4096, 64] float32 rows; as two ATen ops that is an add (read 2, write 1) and a layer norm
// (read 1, write 1, plus its own passes), memory-bound work that cost more than the matmuls
// beside it. Here each row of C channels is summed, normalised and written once.
//
// Same maths as torch.nn.functional.layer_norm: biased variance over the last axis, eps inside
// the square root, two passes over the row (mean, then squared deviations) for accuracy.
// Backward: with s = x + r, xhat = (s - mean) * rstd and g = dy * gamma,
//   ds = rstd * (g - mean(g) - xhat * mean(g * xhat))    (= dx = dr)
//   dgamma = sum_rows dy * xhat,  dbeta = sum_rows dy
// The row sums are accumulated per fixed block of rows and the blocks summed in order, so the
// result does not depend on the number of threads.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

#include "simd.h"

namespace {
constexpr int64_t kBlock = 64;  // rows per partial sum of dgamma / dbeta

bool f32(const torch::Tensor& t) { return t.scalar_type() == torch::kFloat && t.is_contiguous(); }

void check(const torch::Tensor& x, const torch::Tensor& r, const torch::Tensor& gamma) {
  TORCH_CHECK(x.dim() >= 1 && f32(x) && f32(r) && x.sizes() == r.sizes(),
              "add_layer_norm: x and r must be contiguous float32 tensors of one shape");
  TORCH_CHECK(gamma.dim() == 1 && gamma.size(0) == x.size(-1) && f32(gamma),
              "add_layer_norm: gamma must be a contiguous float32 [C] with C the last axis of x");
}
// Rows lo..hi of the forward. CC: the row width as a compile-time constant (a multiple of 8), whose
// sum is held in registers between the passes; 0 = any width, through the output row.
template <int64_t CC>
void forward_rows(const float* X, const float* R, const float* G, const float* BE, float* Y, float* MU, float* RS,
                  int64_t C, float eps, int64_t lo, int64_t hi) {
  for (int64_t i = lo; i < hi; ++i) {
    const float *a = X + i * C, *b = R + i * C;
    float* __restrict o = Y + i * C;
    float mu, rs;
    if constexpr (CC > 0) {
      using ch = simd::Chunks<CC>;
      using vec_t = typename ch::type;
      constexpr int64_t w = ch::width;
      vec_t s[ch::count], acc = {};
      for (int64_t j = 0; j < ch::count; ++j) {
        s[j] = simd::load<vec_t>(a + j * w) + simd::load<vec_t>(b + j * w);
        acc += s[j];
      }
      mu = simd::hsum(acc) / CC;
      vec_t q = {};
      for (int64_t j = 0; j < ch::count; ++j) q += (s[j] - mu) * (s[j] - mu);
      rs = 1.f / std::sqrt(simd::hsum(q) / CC + eps);
      for (int64_t j = 0; j < ch::count; ++j)
        simd::store(o + j * w, (s[j] - mu) * rs * simd::load<vec_t>(G + j * w) + simd::load<vec_t>(BE + j * w));
    } else {
      float s = 0.f;
#pragma omp simd reduction(+ : s)
      for (int64_t k = 0; k < C; ++k) {
        o[k] = a[k] + b[k];
        s += o[k];
      }
      mu = s / C;
      float q = 0.f;
#pragma omp simd reduction(+ : q)
      for (int64_t k = 0; k < C; ++k) q += (o[k] - mu) * (o[k] - mu);
      rs = 1.f / std::sqrt(q / C + eps);
#pragma omp simd
      for (int64_t k = 0; k < C; ++k) o[k] = (o[k] - mu) * rs * G[k] + BE[k];
    }
    MU[i] = mu;
    RS[i] = rs;
  }
}
// Blocks blo..bhi of the backward (each block's dgamma / dbeta partial sums in PG / PB); CC as in
// forward_rows.
template <int64_t CC>
void backward_blocks(const float* X, const float* R, const float* G, const float* DY, const float* MU, const float* RS,
                     float* DS, float* PG, float* PB, int64_t C, int64_t rows, int64_t blo, int64_t bhi) {
  using ch = simd::Chunks<CC>;
  using vec_t = typename ch::type;
  constexpr int64_t w = ch::width;
  const int64_t nv = CC ? ch::count : C;  // vectors per row
  std::vector<float> xhat(C);
  for (int64_t blk = blo; blk < bhi; ++blk) {
    float *pgb = PG + blk * C, *pbb = PB + blk * C;
    for (int64_t i = blk * kBlock; i < std::min(rows, (blk + 1) * kBlock); ++i) {
      const float *a = X + i * C, *b = R + i * C, *gy = DY + i * C;
      const float mu = MU[i], rs = RS[i];
      float m1, m2;
      if constexpr (CC > 0) {
        vec_t mg = {}, mgx = {};
        for (int64_t j = 0; j < nv; ++j) {
          const vec_t dy = simd::load<vec_t>(gy + j * w);
          const vec_t xh = (simd::load<vec_t>(a + j * w) + simd::load<vec_t>(b + j * w) - mu) * rs;
          const vec_t g = dy * simd::load<vec_t>(G + j * w);
          simd::store(xhat.data() + j * w, xh);
          mg += g;
          mgx += g * xh;
          simd::store(pgb + j * w, simd::load<vec_t>(pgb + j * w) + dy * xh);
          simd::store(pbb + j * w, simd::load<vec_t>(pbb + j * w) + dy);
        }
        m1 = simd::hsum(mg) / C, m2 = simd::hsum(mgx) / C;
      } else {  // any width: one float at a time, vectorised by the compiler
        float mg = 0.f, mgx = 0.f;
#pragma omp simd reduction(+ : mg, mgx)
        for (int64_t k = 0; k < C; ++k) {
          const float xh = (a[k] + b[k] - mu) * rs, g = gy[k] * G[k];
          xhat[k] = xh;
          mg += g;
          mgx += g * xh;
          pgb[k] += gy[k] * xh;
          pbb[k] += gy[k];
        }
        m1 = mg / C, m2 = mgx / C;
      }
      float* __restrict o = DS + i * C;
      for (int64_t j = 0; j < nv; ++j) {
        const vec_t g = simd::load<vec_t>(gy + j * w) * simd::load<vec_t>(G + j * w);
        simd::store(o + j * w, rs * (g - m1 - simd::load<vec_t>(xhat.data() + j * w) * m2));
      }
    }
  }
}
}  // namespace

std::vector<torch::Tensor> add_layer_norm_forward(torch::Tensor x, torch::Tensor r, torch::Tensor gamma,
                                                  torch::Tensor beta, double eps) {
  check(x, r, gamma);
  TORCH_CHECK(beta.sizes() == gamma.sizes() && f32(beta), "add_layer_norm: beta must be like gamma");
  const int64_t C = x.size(-1), rows = x.numel() / C;
  auto y = torch::empty_like(x);
  auto mean = torch::empty({rows}, x.options()), rstd = torch::empty({rows}, x.options());
  const float *X = x.data_ptr<float>(), *R = r.data_ptr<float>(), *G = gamma.data_ptr<float>(),
              *BE = beta.data_ptr<float>();
  float *Y = y.data_ptr<float>(), *MU = mean.data_ptr<float>(), *RS = rstd.data_ptr<float>();
  const float e = static_cast<float>(eps);
  at::parallel_for(0, rows, kBlock, [&](int64_t lo, int64_t hi) {
    switch (C) {  // the model's widths: one row in vector registers
      case 64: forward_rows<64>(X, R, G, BE, Y, MU, RS, C, e, lo, hi); break;
      case 128: forward_rows<128>(X, R, G, BE, Y, MU, RS, C, e, lo, hi); break;
      default: forward_rows<0>(X, R, G, BE, Y, MU, RS, C, e, lo, hi);
    }
  });
  return {y, mean, rstd};
}

// Returns ds (the gradient of x and of r), dgamma, dbeta.
std::vector<torch::Tensor> add_layer_norm_backward(torch::Tensor dy, torch::Tensor x, torch::Tensor r,
                                                   torch::Tensor gamma, torch::Tensor mean, torch::Tensor rstd) {
  check(x, r, gamma);
  dy = dy.contiguous();
  TORCH_CHECK(dy.sizes() == x.sizes() && dy.scalar_type() == torch::kFloat, "add_layer_norm: dy must be like x");
  const int64_t C = x.size(-1), rows = x.numel() / C, blocks = (rows + kBlock - 1) / kBlock;
  auto ds = torch::empty_like(x);
  auto pg = torch::zeros({blocks, C}, x.options()), pb = torch::zeros({blocks, C}, x.options());
  const float *X = x.data_ptr<float>(), *R = r.data_ptr<float>(), *G = gamma.data_ptr<float>(),
              *DY = dy.data_ptr<float>(), *MU = mean.data_ptr<float>(), *RS = rstd.data_ptr<float>();
  float *DS = ds.data_ptr<float>(), *PG = pg.data_ptr<float>(), *PB = pb.data_ptr<float>();
  at::parallel_for(0, blocks, 1, [&](int64_t blo, int64_t bhi) {
    switch (C) {
      case 64: backward_blocks<64>(X, R, G, DY, MU, RS, DS, PG, PB, C, rows, blo, bhi); break;
      case 128: backward_blocks<128>(X, R, G, DY, MU, RS, DS, PG, PB, C, rows, blo, bhi); break;
      default: backward_blocks<0>(X, R, G, DY, MU, RS, DS, PG, PB, C, rows, blo, bhi);
    }
  });
  return {ds, pg.sum(0), pb.sum(0)};
}
