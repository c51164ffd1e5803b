// Fused multi-map deformable sampling (Deformable DETR's MSDeformAttn core) for the CPU.
//
//   loc[b,n,m,l,p]  = ref[b,n,l,r(p)] + off[b,n,m,l',p] * scale[l]          r(p) = p / (P / R)
//   a[b,n,m,l,p]    = w[b,n,m,l'',p] * mask[b,n,l,r(p)]                    (mask optional)
//   out[b,n,m,:]    = sum_{l,p} a * bilinear(value_l[b,:,m,:], loc)
//
// value [B, S, M, D]   the L maps stacked along S (map l starts at row starts[l], H_l x W_l
//                      row-major), head m's D channels contiguous (a Linear's output layout)
// ref   [B, N, L, R, 2] reference points, grid_sample coords (gx, gy), align_corners=False
// off   [B, N, M, Lo, P, 2] offsets in cells of map l (Lo = L, or 1: shared by all maps, l' = 0)
// scale [L, 2]          cells -> grid_sample units, (2 / W_l, 2 / H_l)
// w     [B, N, M, Lw, P] weights (Lw = L, or 1: shared, l'' = 0)
// mask  [B, N, L, R]    or empty; a point whose weight a is exactly 0 is skipped: it adds nothing
//                       and has zero gradient (how a camera that cannot see a pillar costs nothing)
// Zero padding outside a map. Building loc and a here saves the memory-bound elementwise
// passes over [B, N, M, L, P] tensors that dominate this op in plain PyTorch.
// Backward threads over (b, m): grad_value[b, :, m, :] is written by one thread (no atomics);
// grad_ref is kept per head and summed over heads by the caller.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <cstring>
#include <vector>

#include "simd.h"

namespace {

struct Dims {
  int64_t B, S, M, D, N, L, R, Lo, P, Lw;
  bool has_mask;
};

Dims check(const torch::Tensor& value, const torch::Tensor& shapes, const torch::Tensor& starts,
           const torch::Tensor& ref, const torch::Tensor& off, const torch::Tensor& scale, const torch::Tensor& w,
           const torch::Tensor& mask) {
  auto f32 = [](const torch::Tensor& t) { return t.scalar_type() == torch::kFloat && t.is_contiguous(); };
  TORCH_CHECK(value.dim() == 4 && f32(value), "deform_sample: value must be a contiguous float32 [B, S, M, D]");
  TORCH_CHECK(ref.dim() == 5 && ref.size(4) == 2 && f32(ref), "deform_sample: ref must be a contiguous float32 [B, N, L, R, 2]");
  TORCH_CHECK(off.dim() == 6 && off.size(5) == 2 && f32(off), "deform_sample: off must be a contiguous float32 [B, N, M, Lo, P, 2]");
  TORCH_CHECK(w.dim() == 5 && f32(w), "deform_sample: w must be a contiguous float32 [B, N, M, Lw, P]");
  TORCH_CHECK(scale.dim() == 2 && scale.size(1) == 2 && f32(scale), "deform_sample: scale must be float32 [L, 2]");
  TORCH_CHECK(shapes.scalar_type() == torch::kLong && starts.scalar_type() == torch::kLong, "deform_sample: shapes/starts int64");
  Dims d{value.size(0), value.size(1), value.size(2), value.size(3), ref.size(1), ref.size(2), ref.size(3),
         off.size(3), off.size(4), w.size(3), mask.numel() > 0};
  TORCH_CHECK(ref.size(0) == d.B && off.size(0) == d.B && w.size(0) == d.B, "deform_sample: batch sizes differ");
  TORCH_CHECK(off.size(1) == d.N && w.size(1) == d.N, "deform_sample: query counts differ");
  TORCH_CHECK(off.size(2) == d.M && w.size(2) == d.M, "deform_sample: head counts differ");
  TORCH_CHECK(w.size(4) == d.P, "deform_sample: w and off have different point counts");
  TORCH_CHECK(d.Lo == 1 || d.Lo == d.L, "deform_sample: off must have 1 or L maps");
  TORCH_CHECK(d.Lw == 1 || d.Lw == d.L, "deform_sample: w must have 1 or L maps");
  TORCH_CHECK(d.P % d.R == 0, "deform_sample: P must be a multiple of R");
  TORCH_CHECK(shapes.size(0) == d.L && starts.size(0) == d.L && scale.size(0) == d.L, "deform_sample: L mismatch");
  if (d.has_mask) {
    TORCH_CHECK(f32(mask) && mask.dim() == 4 && mask.size(0) == d.B && mask.size(1) == d.N && mask.size(2) == d.L &&
                    mask.size(3) == d.R,
                "deform_sample: mask must be a contiguous float32 [B, N, L, R]");
  }
  return d;
}

}  // namespace

// Calls tap(weight, value row) for every in-map bilinear tap of output row (bn, m), in a fixed
// order. The per-point arithmetic (indices, reference, mask, bounds) is hoisted out of the point
// loop: with 4 taps of 16 channels the sampling itself is a few FMAs, so the bookkeeping is what
// costs. Location loc = ref + off * scale in grid_sample coordinates (align_corners=False), pixel
// x = (gx + 1) W / 2 - 1/2; a point whose floor lies two or more pixels outside the map samples nothing.
template <typename Tap4>
inline void for_each_tap(const Dims& d, const float* V, const float* REF, const float* OFF, const float* SC,
                         const float* W, const float* MK, const int64_t* sh, const int64_t* st, int64_t bn, int64_t m,
                         Tap4&& tap) {
  const int64_t MD = d.M * d.D, rep = d.P / d.R;
  const float* ref_bn = REF + bn * d.L * d.R * 2;
  const float* mk_bn = d.has_mask ? MK + bn * d.L * d.R : nullptr;
  const float* vm = V + (bn / d.N) * d.S * MD + m * d.D;  // row s of head m: vm + s * MD
  const float* off_m = OFF + (bn * d.M + m) * d.Lo * d.P * 2;
  const float* w_m = W + (bn * d.M + m) * d.Lw * d.P;
  for (int64_t l = 0; l < d.L; ++l) {
    const int64_t H = sh[2 * l], Wd = sh[2 * l + 1];
    const float* off_l = off_m + (d.Lo == 1 ? 0 : l * d.P * 2);
    const float* w_l = w_m + (d.Lw == 1 ? 0 : l * d.P);
    const float* vl = vm + st[l] * MD;
    const float sx = SC[2 * l], sy = SC[2 * l + 1];
    for (int64_t r = 0; r < d.R; ++r) {
      const float mk = mk_bn ? mk_bn[l * d.R + r] : 1.f;
      if (mk == 0.f) continue;  // every point of this reference has weight 0
      const float rx = ref_bn[2 * (l * d.R + r)], ry = ref_bn[2 * (l * d.R + r) + 1];
      for (int64_t p = r * rep; p < (r + 1) * rep; ++p) {
        const float a = w_l[p] * mk;
        if (a == 0.f) continue;
        const float x = (rx + off_l[2 * p] * sx + 1.f) * 0.5f * Wd - 0.5f;
        const float y = (ry + off_l[2 * p + 1] * sy + 1.f) * 0.5f * H - 0.5f;
        const float x0f = std::floor(x), y0f = std::floor(y);
        if (!(x0f > -2.f && x0f < Wd + 1.f && y0f > -2.f && y0f < H + 1.f)) continue;
        const float fx = x - x0f, fy = y - y0f;
        const int64_t x0 = static_cast<int64_t>(x0f), y0 = static_cast<int64_t>(y0f);
        const bool xin0 = x0 >= 0 && x0 < Wd, xin1 = x0 + 1 >= 0 && x0 + 1 < Wd;
        if (y0 >= 0 && y0 < H) {
          if (xin0) tap(a * ((1 - fx) * (1 - fy)), vl + (y0 * Wd + x0) * MD);
          if (xin1) tap(a * (fx * (1 - fy)), vl + (y0 * Wd + x0 + 1) * MD);
        }
        if (y0 + 1 >= 0 && y0 + 1 < H) {
          if (xin0) tap(a * ((1 - fx) * fy), vl + ((y0 + 1) * Wd + x0) * MD);
          if (xin1) tap(a * (fx * fy), vl + ((y0 + 1) * Wd + x0 + 1) * MD);
        }
      }
    }
  }
}

// One (b, n, m) output row per call; D a template constant for the common head widths, so that
// the row's accumulator is a few register-wide vectors the compiler keeps in registers (simd.h:
// as scalars, or as one vector wider than the registers, it lived on the stack and every FMA
// waited on a store); 0 = any width.
template <int64_t DC>
void forward_rows(const Dims& d, const float* V, const float* REF, const float* OFF, const float* SC, const float* W,
                  const float* MK, const int64_t* sh, const int64_t* st, float* O, int64_t lo, int64_t hi) {
  std::vector<float> acc_buf(DC ? 0 : d.D);
  for (int64_t bn = lo; bn < hi; ++bn) {
    for (int64_t m = 0; m < d.M; ++m) {
      float* __restrict o = O + (bn * d.M + m) * d.D;
      if constexpr (DC > 0) {
        using ch = simd::Chunks<DC>;
        using vec_t = typename ch::type;
        vec_t acc[ch::count] = {};
        for_each_tap(d, V, REF, OFF, SC, W, MK, sh, st, bn, m, [&](float wc, const float* v) {
          for (int64_t j = 0; j < ch::count; ++j) acc[j] += wc * simd::load<vec_t>(v + j * ch::width);
        });
        for (int64_t j = 0; j < ch::count; ++j) simd::store(o + j * ch::width, acc[j]);
      } else {
        float* __restrict acc = acc_buf.data();
        for (int64_t k = 0; k < d.D; ++k) acc[k] = 0.f;
        for_each_tap(d, V, REF, OFF, SC, W, MK, sh, st, bn, m, [&](float wc, const float* __restrict v) {
          for (int64_t k = 0; k < d.D; ++k) acc[k] += wc * v[k];
        });
        for (int64_t k = 0; k < d.D; ++k) o[k] = acc[k];
      }
    }
  }
}

torch::Tensor deform_sample_forward(torch::Tensor value, torch::Tensor shapes, torch::Tensor starts, torch::Tensor ref,
                                    torch::Tensor off, torch::Tensor scale, torch::Tensor w, torch::Tensor mask) {
  const Dims d = check(value, shapes, starts, ref, off, scale, w, mask);
  auto out = torch::empty({d.B, d.N, d.M, d.D}, value.options());  // every row is written
  const float *V = value.data_ptr<float>(), *REF = ref.data_ptr<float>(), *OFF = off.data_ptr<float>();
  const float *SC = scale.data_ptr<float>(), *W = w.data_ptr<float>();
  const float* MK = d.has_mask ? mask.data_ptr<float>() : nullptr;
  float* O = out.data_ptr<float>();
  const int64_t *sh = shapes.data_ptr<int64_t>(), *st = starts.data_ptr<int64_t>();
  at::parallel_for(0, d.B * d.N, 16, [&](int64_t lo, int64_t hi) {
    switch (d.D) {
      case 8: forward_rows<8>(d, V, REF, OFF, SC, W, MK, sh, st, O, lo, hi); break;
      case 16: forward_rows<16>(d, V, REF, OFF, SC, W, MK, sh, st, O, lo, hi); break;
      case 32: forward_rows<32>(d, V, REF, OFF, SC, W, MK, sh, st, O, lo, hi); break;
      default: forward_rows<0>(d, V, REF, OFF, SC, W, MK, sh, st, O, lo, hi);
    }
  });
  return out;
}

// The same loop order as before (threads over (b, m), so grad_value[b, :, m, :] has one writer), with the
// per-point bookkeeping hoisted as in for_each_tap and the same location / weight formulas.
template <int64_t DC>
void backward_rows(const Dims& d, const float* V, const float* REF, const float* OFF, const float* SC, const float* W,
                   const float* MK, const float* GO, const int64_t* sh, const int64_t* st, float* GV, float* GOFF,
                   float* GW, float* GREF, bool need_ref, int64_t lo, int64_t hi) {
  using ch = simd::Chunks<DC>;
  using vec_t = typename ch::type;
  const int64_t D = DC ? DC : d.D, nc = DC ? ch::count : d.D;  // vectors per head row
  const int64_t MD = d.M * D, rep = d.P / d.R;
  for (int64_t bm = lo; bm < hi; ++bm) {
    const int64_t b = bm / d.M, m = bm % d.M;
    const float* vm = V + b * d.S * MD + m * D;
    float* gvm = GV + b * d.S * MD + m * D;
    for (int64_t n = 0; n < d.N; ++n) {
      const int64_t bn = b * d.N + n;
      const float* __restrict go = GO + (bn * d.M + m) * D;
      const float* ref_bn = REF + bn * d.L * d.R * 2;
      const float* mk_bn = d.has_mask ? MK + bn * d.L * d.R : nullptr;
      const int64_t om = (bn * d.M + m) * d.Lo * d.P * 2, wm = (bn * d.M + m) * d.Lw * d.P;
      for (int64_t l = 0; l < d.L; ++l) {
        const int64_t Hi = sh[2 * l], Wi = sh[2 * l + 1];
        const float H = static_cast<float>(Hi), Wd = static_cast<float>(Wi);
        const int64_t ol = om + (d.Lo == 1 ? 0 : l * d.P * 2), wl = wm + (d.Lw == 1 ? 0 : l * d.P);
        const float* vl = vm + st[l] * MD;
        float* gvl = gvm + st[l] * MD;
        const float sx = SC[2 * l], sy = SC[2 * l + 1];
        for (int64_t r = 0; r < d.R; ++r) {
          const float mk = mk_bn ? mk_bn[l * d.R + r] : 1.f;
          if (mk == 0.f) continue;  // every point of this reference has weight 0 (and zero gradient)
          const float rx = ref_bn[2 * (l * d.R + r)], ry = ref_bn[2 * (l * d.R + r) + 1];
          for (int64_t p = r * rep; p < (r + 1) * rep; ++p) {
            const float a = W[wl + p] * mk;
            if (a == 0.f) continue;
            const float x = (rx + OFF[ol + 2 * p] * sx + 1.f) * 0.5f * Wd - 0.5f;
            const float y = (ry + OFF[ol + 2 * p + 1] * sy + 1.f) * 0.5f * H - 0.5f;
            const float x0f = std::floor(x), y0f = std::floor(y);
            const float fx = x - x0f, fy = y - y0f;
            if (!(x0f > -2.f && x0f < Wd + 1.f && y0f > -2.f && y0f < H + 1.f)) continue;  // far outside, or NaN
            const int64_t x0 = static_cast<int64_t>(x0f), y0 = static_cast<int64_t>(y0f);
            const float ws[4] = {(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy};
            // prod[c] = go * v_c elementwise (summed over the chunks), corner c: 0 (x0, y0), 1 (x0+1, y0),
            // 2 (x0, y0+1), 3 (x0+1, y0+1); zero for a corner outside. The three reductions below are
            // linear in the dot products dot(go, v_c) = hsum(prod[c]), so they are taken on the vectors
            // and summed across lanes once each.
            vec_t prod[4] = {};
            for (int c = 0; c < 4; ++c) {
              const int64_t xc = x0 + (c & 1), yc = y0 + (c >> 1);
              if (xc < 0 || xc >= Wi || yc < 0 || yc >= Hi) continue;
              const float* __restrict v = vl + (yc * Wi + xc) * MD;
              float* __restrict gv = gvl + (yc * Wi + xc) * MD;
              const float wc = a * ws[c];
              if constexpr (DC > 0) {
                for (int64_t j = 0; j < nc; ++j) {
                  const vec_t g = simd::load<vec_t>(go + j * ch::width);
                  prod[c] += g * simd::load<vec_t>(v + j * ch::width);
                  simd::store(gv + j * ch::width, simd::load<vec_t>(gv + j * ch::width) + wc * g);
                }
              } else {  // any width: one float at a time, vectorised by the compiler
                float acc = 0.f;
#pragma omp simd reduction(+ : acc)
                for (int64_t k = 0; k < D; ++k) {
                  acc += go[k] * v[k];
                  gv[k] += wc * go[k];
                }
                prod[c] = acc;
              }
            }
            const float sampled =
                simd::hsum(ws[0] * prod[0] + ws[1] * prod[1] + ws[2] * prod[2] + ws[3] * prod[3]);
            // d pixel / d grid = W/2, H/2
            const float dfx = simd::hsum((1 - fy) * (prod[1] - prod[0]) + fy * (prod[3] - prod[2]));
            const float dfy = simd::hsum((1 - fx) * (prod[2] - prod[0]) + fx * (prod[3] - prod[1]));
            GW[wl + p] += sampled * mk;
            const float ggx = a * dfx * 0.5f * Wd, ggy = a * dfy * 0.5f * H;
            GOFF[ol + 2 * p] += ggx * sx;
            GOFF[ol + 2 * p + 1] += ggy * sy;
            if (need_ref) {
              const int64_t kr = (((b * d.M + m) * d.N + n) * d.L + l) * d.R + r;
              GREF[2 * kr] += ggx;
              GREF[2 * kr + 1] += ggy;
            }
          }
        }
      }
    }
  }
}

// Returns grad_value [B, S, M, D], grad_ref_per_head [B, M, N, L, R, 2] (sum over M is grad_ref),
// grad_off (shape of off), grad_w (shape of w).
std::vector<torch::Tensor> deform_sample_backward(torch::Tensor grad_out, torch::Tensor value, torch::Tensor shapes,
                                    torch::Tensor starts, torch::Tensor ref, torch::Tensor off, torch::Tensor scale,
                                    torch::Tensor w, torch::Tensor mask, bool need_ref) {
  const Dims d = check(value, shapes, starts, ref, off, scale, w, mask);
  grad_out = grad_out.contiguous();
  auto gvalue = torch::zeros_like(value);
  auto goff = torch::zeros_like(off);
  auto gw = torch::zeros_like(w);
  auto gref = need_ref ? torch::zeros({d.B, d.M, d.N, d.L, d.R, 2}, ref.options()) : torch::Tensor();
  const float *V = value.data_ptr<float>(), *REF = ref.data_ptr<float>(), *OFF = off.data_ptr<float>();
  const float *SC = scale.data_ptr<float>(), *W = w.data_ptr<float>(), *GO = grad_out.data_ptr<float>();
  const float* MK = d.has_mask ? mask.data_ptr<float>() : nullptr;
  float *GV = gvalue.data_ptr<float>(), *GOFF = goff.data_ptr<float>(), *GW = gw.data_ptr<float>();
  float* GREF = need_ref ? gref.data_ptr<float>() : nullptr;
  const int64_t *sh = shapes.data_ptr<int64_t>(), *st = starts.data_ptr<int64_t>();
  at::parallel_for(0, d.B * d.M, 1, [&](int64_t lo, int64_t hi) {
    switch (d.D) {
      case 8: backward_rows<8>(d, V, REF, OFF, SC, W, MK, GO, sh, st, GV, GOFF, GW, GREF, need_ref, lo, hi); break;
      case 16: backward_rows<16>(d, V, REF, OFF, SC, W, MK, GO, sh, st, GV, GOFF, GW, GREF, need_ref, lo, hi); break;
      case 32: backward_rows<32>(d, V, REF, OFF, SC, W, MK, GO, sh, st, GV, GOFF, GW, GREF, need_ref, lo, hi); break;
      default: backward_rows<0>(d, V, REF, OFF, SC, W, MK, GO, sh, st, GV, GOFF, GW, GREF, need_ref, lo, hi);
    }
  });
  return {gvalue, need_ref ? gref : torch::Tensor(), goff, gw};
}

