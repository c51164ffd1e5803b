// Latent rendering's conditional probability and ray feature (model/latent_rendering.py) for the CPU.
//
// x [S, 2, N]: p and f of every BEV cell (N = groups x batch, innermost). Every cell q has a
// fixed 2-D ray of K waypoints; waypoint k reads the map bilinearly through 4 taps
// (idx [Q, K, 4] rows of x, -1 for none; wt [Q, K, 4]). nearer [Q]: waypoints strictly nearer
// than the cell centre. Per cell and column, with free_k = max(1 - p_k, 1e-6):
//   T_k = prod_{j<k} free_j,  P_k = p_k T_k,  R = sum_k P_k f_k / (sum_k P_k + eps),
//   P = p_q T_nearer
// The same maths as the sparse-matrix path (_LatentRender, which takes exp of cumulative log
// sums because its sums along rays are matmuls); here a cell's whole ray is one sequential
// pass, so the transmittance is a running product (no exp / log), the columns fill SIMD
// lanes, nothing [K, Q, N]-sized is stored, and backward recomputes the ray into a [K, N]
// scratch per cell. Backward, per waypoint (gl_k = sum_{j>k} gPw_j P_j + [k < nearer] gP P):
//   gPw_k = (f_k - R) gR / den,  gf_k = P_k gR / den,  gp_k = gPw_k T_k - gl_k / free_k.
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

void check(const torch::Tensor& x, const torch::Tensor& idx, const torch::Tensor& wt, const torch::Tensor& nearer) {
  TORCH_CHECK(x.dim() == 3 && x.size(1) == 2 && x.scalar_type() == torch::kFloat && x.is_contiguous(),
              "latent_render: x must be a contiguous float32 [S, 2, N]");
  TORCH_CHECK(idx.dim() == 3 && idx.size(2) == 4 && idx.scalar_type() == torch::kLong && idx.is_contiguous(),
              "latent_render: idx must be a contiguous int64 [Q, K, 4]");
  TORCH_CHECK(wt.sizes() == idx.sizes() && wt.scalar_type() == torch::kFloat && wt.is_contiguous(),
              "latent_render: wt must be a contiguous float32 like idx");
  TORCH_CHECK(nearer.dim() == 1 && nearer.size(0) == idx.size(0) && nearer.scalar_type() == torch::kLong,
              "latent_render: nearer must be int64 [Q]");
  TORCH_CHECK(idx.size(0) == x.size(0), "latent_render: one ray per cell (Q == S)");
}

// Waypoint k of cell q: raw p and f, read through its taps, into rp[N], rf[N].
inline void read(const float* X, const int64_t* id, const float* w, int64_t N, float* __restrict rp,
                 float* __restrict rf) {
  std::fill(rp, rp + N, 0.f);
  std::fill(rf, rf + N, 0.f);
  for (int t = 0; t < 4; ++t) {
    if (id[t] < 0) continue;
    const float wt = w[t];
    const float* __restrict xp = X + id[t] * 2 * N;
    const float* __restrict xf = xp + N;
#pragma omp simd
    for (int64_t n = 0; n < N; ++n) {
      rp[n] += wt * xp[n];
      rf[n] += wt * xf[n];
    }
  }
}

// Waypoints of cell q's ray that read anything: rays run outwards, so once a waypoint has no
// tap (beyond the map) none after it has one.
inline int64_t ray_length(const int64_t* ID, int64_t q, int64_t K) {
  int64_t k = 0;
  for (; k < K; ++k) {
    const int64_t* id = ID + (q * K + k) * 4;
    if (id[0] < 0 && id[1] < 0 && id[2] < 0 && id[3] < 0) break;
  }
  return k;
}

}  // namespace

std::vector<torch::Tensor> latent_render_forward(torch::Tensor x, torch::Tensor idx, torch::Tensor wt,
                                                 torch::Tensor nearer, double eps) {
  check(x, idx, wt, nearer);
  const int64_t S = x.size(0), N = x.size(2), K = idx.size(1);
  auto P = torch::empty({S, N}, x.options());
  auto R = torch::empty({S, N}, x.options());
  const float* X = x.data_ptr<float>();
  const int64_t* ID = idx.data_ptr<int64_t>();
  const float* WT = wt.data_ptr<float>();
  const int64_t* NQ = nearer.data_ptr<int64_t>();
  float *PO = P.data_ptr<float>(), *RO = R.data_ptr<float>();
  const float e = static_cast<float>(eps);
  at::parallel_for(0, S, 16, [&](int64_t lo, int64_t hi) {
    std::vector<float> buf(5 * N);
    float *rp = buf.data(), *rf = rp + N, *c = rf + N, *sp = c + N, *spf = sp + N;
    for (int64_t q = lo; q < hi; ++q) {
      std::fill(c, c + N, 1.f);           // running transmittance T_k
      std::fill(sp, sp + 2 * N, 0.f);     // sp, spf
      float* __restrict Pq = PO + q * N;
      const int64_t nq = NQ[q];
      const int64_t Kq = ray_length(ID, q, K);
      std::fill(Pq, Pq + N, 1.f);  // transmittance before the cell: 1 if no waypoint is nearer
      for (int64_t k = 0; k < Kq; ++k) {
        read(X, ID + (q * K + k) * 4, WT + (q * K + k) * 4, N, rp, rf);
#pragma omp simd
        for (int64_t n = 0; n < N; ++n) {
          const float Pw = rp[n] * c[n];
          sp[n] += Pw;
          spf[n] += Pw * rf[n];
          c[n] *= std::max(1.f - rp[n], 1e-6f);
        }
        if (k == nq - 1) std::copy(c, c + N, Pq);  // stash T before the cell
      }
      const float* __restrict pq = X + q * 2 * N;
      float* __restrict Rq = RO + q * N;
#pragma omp simd
      for (int64_t n = 0; n < N; ++n) {
        Pq[n] = pq[n] * Pq[n];
        Rq[n] = spf[n] / (sp[n] + e);
      }
    }
  });
  return {P, R};
}

// Gradient of (P, R) -> x. gP, gR [S, N]; P, R from forward.
torch::Tensor latent_render_backward(torch::Tensor gP, torch::Tensor gR, torch::Tensor x, torch::Tensor idx,
                                     torch::Tensor wt, torch::Tensor nearer, torch::Tensor P, torch::Tensor R,
                                     double eps) {
  check(x, idx, wt, nearer);
  gP = gP.contiguous();
  gR = gR.contiguous();
  const int64_t S = x.size(0), N = x.size(2), K = idx.size(1);
  const float* X = x.data_ptr<float>();
  const int64_t* ID = idx.data_ptr<int64_t>();
  const float* WT = wt.data_ptr<float>();
  const int64_t* NQ = nearer.data_ptr<int64_t>();
  const float *GP = gP.data_ptr<float>(), *GR = gR.data_ptr<float>(), *PP = P.data_ptr<float>(), *RR = R.data_ptr<float>();
  const float e = static_cast<float>(eps);
  // Rays of different cells share waypoints: each thread scatters into its own gradient copy.
  const int nthreads = at::get_num_threads();
  std::vector<torch::Tensor> partial(nthreads);
  for (int t = 0; t < nthreads; ++t) partial[t] = torch::zeros_like(x);
  at::parallel_for(0, S, 16, [&](int64_t lo, int64_t hi) {
    float* GX = partial[at::get_thread_num()].data_ptr<float>();
    std::vector<float> ray(4 * K * N), tmp(4 * N);
    // per waypoint: raw p, f, T (transmittance before it), free (1 - p, clamped)
    float *rp = ray.data(), *rf = rp + K * N, *T = rf + K * N, *fr = T + K * N;
    float *c = tmp.data(), *sp = c + N, *gr = sp + N, *gl = gr + N;
    for (int64_t q = lo; q < hi; ++q) {
      std::fill(c, c + N, 1.f);  // running transmittance
      std::fill(sp, sp + N, 0.f);
      const int64_t Kq = ray_length(ID, q, K);
      const int64_t nq = NQ[q];
      float* __restrict gxq = GX + q * 2 * N;
      const float *gPq = GP + q * N, *gRq = GR + q * N, *Pq = PP + q * N, *Rq = RR + q * N;
      if (nq == 0) {  // dP / dp_q = T before the cell = 1
#pragma omp simd
        for (int64_t n = 0; n < N; ++n) gxq[n] += gPq[n];
      }
      for (int64_t k = 0; k < Kq; ++k) {
        float *p = rp + k * N, *f = rf + k * N, *Tk = T + k * N, *fk = fr + k * N;
        read(X, ID + (q * K + k) * 4, WT + (q * K + k) * 4, N, p, f);
#pragma omp simd
        for (int64_t n = 0; n < N; ++n) {
          Tk[n] = c[n];
          sp[n] += p[n] * c[n];
          fk[n] = std::max(1.f - p[n], 1e-6f);
          c[n] *= fk[n];
        }
        if (k == nq - 1) {  // dP / dp_q = T before the cell
#pragma omp simd
          for (int64_t n = 0; n < N; ++n) gxq[n] += gPq[n] * c[n];
        }
      }
#pragma omp simd
      for (int64_t n = 0; n < N; ++n) {
        gr[n] = gRq[n] / (sp[n] + e);
        gl[n] = 0.f;  // running sum_{j > k} gPw_j Pw_j
      }
      for (int64_t k = Kq - 1; k >= 0; --k) {
        const float *p = rp + k * N, *f = rf + k * N, *Tk = T + k * N, *fk = fr + k * N;
        // scratch for this waypoint's gradients wrt its raw p and f
        float* gpw = sp;  // sp is no longer needed
        float* gfw = c;
        const float near = k < nq ? 1.f : 0.f;
#pragma omp simd
        for (int64_t n = 0; n < N; ++n) {
          const float Pw = p[n] * Tk[n];
          const float gPw = (f[n] - Rq[n]) * gr[n];
          gfw[n] = Pw * gr[n];
          // gl_k = sum_{j > k} gPw_j Pw_j + [k < nq] gP P   (gl holds the sum over j > k)
          const float glk = gl[n] + near * gPq[n] * Pq[n];
          gpw[n] = gPw * Tk[n] - (fk[n] > 1e-6f ? glk / fk[n] : 0.f);
          gl[n] += gPw * Pw;
        }
        const int64_t* id = ID + (q * K + k) * 4;
        const float* w = WT + (q * K + k) * 4;
        for (int t = 0; t < 4; ++t) {
          if (id[t] < 0) continue;
          float* __restrict gxp = GX + id[t] * 2 * N;
          float* __restrict gxf = gxp + N;
          const float wt_ = w[t];
#pragma omp simd
          for (int64_t n = 0; n < N; ++n) {
            gxp[n] += wt_ * gpw[n];
            gxf[n] += wt_ * gfw[n];
          }
        }
      }
    }
  });
  torch::Tensor gx = partial[0];
  for (int t = 1; t < nthreads; ++t) gx.add_(partial[t]);
  return gx;
}
