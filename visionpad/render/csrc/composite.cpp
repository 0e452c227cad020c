// Stage 3 of visionpad.render.rasterize (composite_tiles) as loops over each tile's list, forward and backward.
//
// Why hand-written: on CPU no maintained library composites sorted Gaussian lists (gsplat and the Inria
// rasterizer are CUDA-only). The PyTorch path evaluates every (pair, pixel) of a padded depth chunk as
// [tiles, length, pixels] tensors; here each pixel walks its tile's list front to back and stops where its
// transmittance would fall to TRANSMITTANCE_THRESHOLD, as gsplat's CUDA kernel does (a tile stops when all its
// pixels have). The semantics are the PyTorch path's exactly (same constants, same stop rule, same closed-form
// backward: see _CompositeChunk in _torch_impl.py); tests/render/test_rasterize.py runs every case on both.
//
// Tiles are independent and own disjoint ranges of the list entries, so they run in parallel (ATen's
// parallel_for, i.e. torch's intra-op threads) and the per-entry gradients are written without races; the
// caller sums them per pair with index_add (deterministic).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

#if defined(__GLIBC__) && defined(__x86_64__) && defined(__SSE2__)
#include <immintrin.h>
// glibc's vector exp (libmvec, <= 4 ulp): what `omp simd` would call under -ffast-math, called here directly so
// that the rest of the file keeps IEEE semantics (NaN and infinity comparisons matter in the masks below)
extern "C" __m128 _ZGVbN4v_expf(__m128);
extern "C" __m128d _ZGVbN2v_exp(__m128d);
#define VISIONPAD_LIBMVEC 1
#endif

namespace {

// y[i] = exp(x[i]) for i < n. One overload per precision and not a template: each calls its own libmvec kernel
// and SSE intrinsics (4 floats / 2 doubles per vector), so the two bodies share their shape only.
inline void vexp(const float* x, float* y, int64_t n) {
  int64_t i = 0;
#ifdef VISIONPAD_LIBMVEC
  for (; i + 4 <= n; i += 4) _mm_storeu_ps(y + i, _ZGVbN4v_expf(_mm_loadu_ps(x + i)));
#endif
  for (; i < n; ++i) y[i] = std::exp(x[i]);
}

inline void vexp(const double* x, double* y, int64_t n) {
  int64_t i = 0;
#ifdef VISIONPAD_LIBMVEC
  for (; i + 2 <= n; i += 2) _mm_storeu_pd(y + i, _ZGVbN2v_exp(_mm_loadu_pd(x + i)));
#endif
  for (; i < n; ++i) y[i] = std::exp(x[i]);
}

// One list entry over a tile's P pixels: the Mahalanobis term sigma = 0.5 (a dx^2 + c dy^2) + b dx dy of the
// conic (a, b, c) at each pixel sample, and exp(-sigma) (ns is scratch)
template <typename scalar_t>
inline void falloff(const scalar_t* px, const scalar_t* py, int64_t P, scalar_t mx, scalar_t my, scalar_t a,
                    scalar_t b, scalar_t cc, scalar_t* sigma, scalar_t* ns, scalar_t* ex) {
#pragma omp simd
  for (int64_t p = 0; p < P; ++p) {
    const scalar_t dx = px[p] - mx, dy = py[p] - my;
    sigma[p] = scalar_t(0.5) * (a * dx * dx + cc * dy * dy) + b * dx * dy;
    ns[p] = -sigma[p];
  }
  vexp(ns, ex, P);
}

template <typename scalar_t>
struct Consts {
  scalar_t alpha_threshold, max_alpha, transmittance_threshold;
};

// Each pixel walks its tile's list front to back (forward) and back to front from its last composited pair
// (backward). The pixels of a tile run side by side: each list entry's parameters are read once per tile and the
// per-pixel work is a branch-free loop the compiler vectorises (`omp simd`, libmvec's exp), the conditions of the
// PyTorch path (sigma >= 0, alpha >= ALPHA_THRESHOLD, the transmittance stop) combined with bitwise & and selects.

template <typename scalar_t>
void forward_tiles(const scalar_t* m2d, const scalar_t* conic, const scalar_t* opac, const scalar_t* feat,
                   const int64_t* pairs, const int64_t* starts, const int64_t* counts, const int64_t* ox,
                           const int64_t* oy, int64_t nt, int64_t ts, int64_t F, Consts<scalar_t> c, scalar_t* acc,
                           scalar_t* T_out, int32_t* last_out, int64_t* evaluated) {
  const int64_t P = ts * ts;
  std::vector<int64_t> eval_per_tile(nt, 0);
  at::parallel_for(0, nt, 1, [&](int64_t t0, int64_t t1) {
    std::vector<scalar_t> px(P), py(P), T(P), w(P), accl(F * P), sg(P), ns(P), ex(P);
    std::vector<int32_t> last(P), live(P);
    scalar_t* sgp = sg.data(); scalar_t* nsp = ns.data(); scalar_t* exp_ = ex.data();
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t s = starts[t], n = counts[t];
      for (int64_t p = 0; p < P; ++p) {
        px[p] = scalar_t(ox[t] + p % ts) + scalar_t(0.5);
        py[p] = scalar_t(oy[t] + p / ts) + scalar_t(0.5);
        T[p] = 1;
        last[p] = 0;
        live[p] = 1;
      }
      std::fill(accl.begin(), accl.end(), scalar_t(0));
      int64_t ev = 0, alive = P;
      scalar_t* pxp = px.data(); scalar_t* pyp = py.data(); scalar_t* Tp = T.data(); scalar_t* wp = w.data();
      int32_t* lastp = last.data(); int32_t* livep = live.data();
      for (int64_t k = 0; k < n && alive > 0; ++k) {
        const int64_t g = pairs[s + k];
        const scalar_t mx = m2d[2 * g], my = m2d[2 * g + 1];
        const scalar_t a = conic[3 * g], b = conic[3 * g + 1], cc = conic[3 * g + 2], o = opac[g];
        const int32_t k1 = int32_t(k + 1);
        falloff(pxp, pyp, P, mx, my, a, b, cc, sgp, nsp, exp_);
        int64_t still = 0;
        // branch-free (bitwise & of the conditions, selects): the loop vectorises
#pragma omp simd reduction(+ : still)
        for (int64_t p = 0; p < P; ++p) {
          const scalar_t raw = o * exp_[p];
          const scalar_t alpha = raw < c.max_alpha ? raw : c.max_alpha;
          const int32_t ok = livep[p] & int32_t(sgp[p] >= 0) & int32_t(alpha >= c.alpha_threshold);
          const scalar_t Tn = Tp[p] * (1 - alpha);
          const int32_t stop = ok & int32_t(Tn <= c.transmittance_threshold);
          const int32_t use = ok & (1 - stop);
          wp[p] = use ? alpha * Tp[p] : scalar_t(0);
          Tp[p] = use ? Tn : Tp[p];
          lastp[p] = use ? k1 : lastp[p];
          livep[p] = livep[p] & (1 - stop);
          still += livep[p];
        }
        ev += alive;  // the pixels still compositing evaluated this pair
        alive = still;
        const scalar_t* fg = feat + g * F;
        for (int64_t f = 0; f < F; ++f) {
          scalar_t* af = accl.data() + f * P;
          const scalar_t ff = fg[f];
#pragma omp simd
          for (int64_t p = 0; p < P; ++p) af[p] += wp[p] * ff;
        }
      }
      for (int64_t p = 0; p < P; ++p) {
        for (int64_t f = 0; f < F; ++f) acc[(t * P + p) * F + f] = accl[f * P + p];
        T_out[t * P + p] = T[p];
        last_out[t * P + p] = last[p];
      }
      eval_per_tile[t] = ev;
    }
  });
  int64_t total = 0;
  for (int64_t t = 0; t < nt; ++t) total += eval_per_tile[t];
  *evaluated = total;
}

template <typename scalar_t>
void backward_tiles(const scalar_t* m2d, const scalar_t* conic, const scalar_t* opac, const scalar_t* feat,
                            const int64_t* pairs, const int64_t* starts, const int64_t* ox, const int64_t* oy,
                            int64_t nt, int64_t ts, int64_t F, Consts<scalar_t> c, const scalar_t* T_final,
                            const int32_t* last_in, const scalar_t* g_acc, const scalar_t* g_T, scalar_t* d_m2d,
                            scalar_t* d_conic, scalar_t* d_opac, scalar_t* d_feat) {
  const int64_t P = ts * ts;
  at::parallel_for(0, nt, 1, [&](int64_t t0, int64_t t1) {
    std::vector<scalar_t> px(P), py(P), T(P), S(P), G(P), wv(P), ga(F * P), sg(P), ns(P), ex(P);
    std::vector<int32_t> last(P);
    scalar_t* sgp = sg.data(); scalar_t* nsp = ns.data(); scalar_t* exp_ = ex.data();
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t s = starts[t];
      int32_t kmax = 0;
      for (int64_t p = 0; p < P; ++p) {
        px[p] = scalar_t(ox[t] + p % ts) + scalar_t(0.5);
        py[p] = scalar_t(oy[t] + p / ts) + scalar_t(0.5);
        T[p] = T_final[t * P + p];
        S[p] = T[p] * g_T[t * P + p];  // sum over later pairs of w_j G_j, plus T_out dL/dT_out
        last[p] = last_in[t * P + p];
        kmax = last[p] > kmax ? last[p] : kmax;
        for (int64_t f = 0; f < F; ++f) ga[f * P + p] = g_acc[(t * P + p) * F + f];
      }
      scalar_t* pxp = px.data(); scalar_t* pyp = py.data(); scalar_t* Tp = T.data(); scalar_t* Sp = S.data();
      scalar_t* Gp = G.data(); scalar_t* wvp = wv.data(); const int32_t* lastp = last.data();
      for (int64_t k = int64_t(kmax) - 1; k >= 0; --k) {
        const int64_t e = s + k, g = pairs[e];
        const scalar_t mx = m2d[2 * g], my = m2d[2 * g + 1];
        const scalar_t a = conic[3 * g], b = conic[3 * g + 1], cc = conic[3 * g + 2], o = opac[g];
        const scalar_t* fg = feat + g * F;
        for (int64_t p = 0; p < P; ++p) Gp[p] = 0;
        for (int64_t f = 0; f < F; ++f) {
          const scalar_t* gf = ga.data() + f * P;
          const scalar_t ff = fg[f];
#pragma omp simd
          for (int64_t p = 0; p < P; ++p) Gp[p] += gf[p] * ff;
        }
        falloff(pxp, pyp, P, mx, my, a, b, cc, sgp, nsp, exp_);
        scalar_t s_opac = 0, s_c0 = 0, s_c1 = 0, s_c2 = 0, s_mx = 0, s_my = 0;
#pragma omp simd reduction(+ : s_opac, s_c0, s_c1, s_c2, s_mx, s_my)
        for (int64_t p = 0; p < P; ++p) {
          const scalar_t dx = pxp[p] - mx, dy = pyp[p] - my;
          const scalar_t ex_p = exp_[p];
          const scalar_t raw = o * ex_p;
          const scalar_t alpha = raw < c.max_alpha ? raw : c.max_alpha;
          const int32_t ok = int32_t(k < lastp[p]) & int32_t(sgp[p] >= 0) & int32_t(alpha >= c.alpha_threshold);
          const scalar_t one_minus = 1 - alpha;
          const scalar_t T_before = Tp[p] / one_minus;
          const scalar_t w = alpha * T_before;
          const scalar_t d_a = T_before * Gp[p] - Sp[p] / one_minus;
          Sp[p] = ok ? Sp[p] + w * Gp[p] : Sp[p];
          Tp[p] = ok ? T_before : Tp[p];
          wvp[p] = ok ? w : scalar_t(0);
          // through alpha = min(o exp(-sigma), MAX_ALPHA): unclamped only
          const scalar_t d_raw = (ok & int32_t(raw <= c.max_alpha)) ? d_a : scalar_t(0);
          const scalar_t d_sigma = -d_raw * raw;
          s_opac += d_raw * ex_p;
          s_c0 += scalar_t(0.5) * d_sigma * dx * dx;
          s_c1 += d_sigma * dx * dy;
          s_c2 += scalar_t(0.5) * d_sigma * dy * dy;
          s_mx += -d_sigma * (a * dx + b * dy);
          s_my += -d_sigma * (cc * dy + b * dx);
        }
        d_opac[e] = s_opac;
        d_conic[3 * e] = s_c0;
        d_conic[3 * e + 1] = s_c1;
        d_conic[3 * e + 2] = s_c2;
        d_m2d[2 * e] = s_mx;
        d_m2d[2 * e + 1] = s_my;
        for (int64_t f = 0; f < F; ++f) {
          const scalar_t* gf = ga.data() + f * P;
          scalar_t sf = 0;
#pragma omp simd reduction(+ : sf)
          for (int64_t p = 0; p < P; ++p) sf += wvp[p] * gf[p];
          d_feat[e * F + f] = sf;
        }
      }
    }
  });
}

void check(const at::Tensor& x, const char* name) {
  TORCH_CHECK(x.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(x.is_contiguous(), name, " must be contiguous");
}

}  // namespace

// (acc [nt,P,F], T [nt,P], last [nt,P] int32, evaluated pairs int64)
std::vector<at::Tensor> composite_forward(at::Tensor m2d, at::Tensor conic, at::Tensor opac, at::Tensor feat,
                                          at::Tensor pairs, at::Tensor starts, at::Tensor counts, at::Tensor ox,
                                          at::Tensor oy, int64_t tile_size, double alpha_threshold, double max_alpha,
                                          double transmittance_threshold) {
  for (auto* x : {&m2d, &conic, &opac, &feat, &pairs, &starts, &counts, &ox, &oy}) check(*x, "input");
  const int64_t nt = starts.size(0), P = tile_size * tile_size, F = feat.size(1);
  auto acc = at::zeros({nt, P, F}, feat.options());
  auto T = at::ones({nt, P}, feat.options());
  auto last = at::zeros({nt, P}, feat.options().dtype(at::kInt));
  auto evaluated = at::zeros({1}, feat.options().dtype(at::kLong));
  AT_DISPATCH_FLOATING_TYPES(feat.scalar_type(), "composite_forward", [&] {
    Consts<scalar_t> c{scalar_t(alpha_threshold), scalar_t(max_alpha), scalar_t(transmittance_threshold)};
    forward_tiles<scalar_t>(m2d.data_ptr<scalar_t>(), conic.data_ptr<scalar_t>(), opac.data_ptr<scalar_t>(),
                            feat.data_ptr<scalar_t>(), pairs.data_ptr<int64_t>(), starts.data_ptr<int64_t>(),
                            counts.data_ptr<int64_t>(), ox.data_ptr<int64_t>(), oy.data_ptr<int64_t>(), nt, tile_size,
                            F, c, acc.data_ptr<scalar_t>(), T.data_ptr<scalar_t>(), last.data_ptr<int32_t>(),
                            evaluated.data_ptr<int64_t>());
  });
  return {acc, T, last, evaluated};
}

// per list entry: (d_m2d [E,2], d_conic [E,3], d_opac [E], d_feat [E,F])
std::vector<at::Tensor> composite_backward(at::Tensor m2d, at::Tensor conic, at::Tensor opac, at::Tensor feat,
                                           at::Tensor pairs, at::Tensor starts, at::Tensor ox, at::Tensor oy,
                                           int64_t tile_size, double alpha_threshold, double max_alpha,
                                           double transmittance_threshold, at::Tensor T_final, at::Tensor last,
                                           at::Tensor g_acc, at::Tensor g_T) {
  for (auto* x : {&m2d, &conic, &opac, &feat, &pairs, &starts, &ox, &oy, &T_final, &last, &g_acc, &g_T})
    check(*x, "input");
  const int64_t nt = starts.size(0), F = feat.size(1), E = pairs.size(0);
  auto d_m2d = at::zeros({E, 2}, feat.options());
  auto d_conic = at::zeros({E, 3}, feat.options());
  auto d_opac = at::zeros({E}, feat.options());
  auto d_feat = at::zeros({E, F}, feat.options());
  AT_DISPATCH_FLOATING_TYPES(feat.scalar_type(), "composite_backward", [&] {
    Consts<scalar_t> c{scalar_t(alpha_threshold), scalar_t(max_alpha), scalar_t(transmittance_threshold)};
    backward_tiles<scalar_t>(m2d.data_ptr<scalar_t>(), conic.data_ptr<scalar_t>(), opac.data_ptr<scalar_t>(),
                             feat.data_ptr<scalar_t>(), pairs.data_ptr<int64_t>(), starts.data_ptr<int64_t>(),
                             ox.data_ptr<int64_t>(), oy.data_ptr<int64_t>(), nt, tile_size, F, c,
                             T_final.data_ptr<scalar_t>(), last.data_ptr<int32_t>(), g_acc.data_ptr<scalar_t>(),
                             g_T.data_ptr<scalar_t>(), d_m2d.data_ptr<scalar_t>(), d_conic.data_ptr<scalar_t>(),
                             d_opac.data_ptr<scalar_t>(), d_feat.data_ptr<scalar_t>());
  });
  return {d_m2d, d_conic, d_opac, d_feat};
}
