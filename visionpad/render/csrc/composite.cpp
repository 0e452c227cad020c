// Stage 3 of visionpad.render.rasterize (composite_tiles) as one loop per pixel, forward and backward.
//
// Why hand-written: on CPU no maintained library composites sorted Gaussian lists (gsplat and the Inria
// rasterizer are CUDA-only). The PyTorch path evaluates every (pair, pixel) of a padded depth chunk as
// [tiles, length, pixels] tensors; here each pixel walks its tile's list front to back and stops where its
// transmittance would fall to TRANSMITTANCE_THRESHOLD, as gsplat's CUDA kernel does. The semantics are the
// PyTorch path's exactly (same constants, same stop rule, same closed-form backward: see _CompositeChunk in
// rasterize.py); tests/render/test_compiled.py compares the two, forward and backward.
//
// Tiles are independent and own disjoint ranges of the list entries, so they run in parallel (ATen's
// parallel_for, i.e. torch's intra-op threads) and the per-entry gradients are written without races; the
// caller sums them per pair with index_add (deterministic).
#include <torch/extension.h>
#include <ATen/Parallel.h>

#include <cmath>
#include <vector>

namespace {

template <typename scalar_t>
struct Consts {
  scalar_t alpha_threshold, max_alpha, transmittance_threshold;
};

template <typename scalar_t>
void forward_tiles(const scalar_t* m2d, const scalar_t* conic, const scalar_t* opac, const scalar_t* feat,
                   const int64_t* pairs, const int64_t* starts, const int64_t* counts, const int64_t* ox,
                   const int64_t* oy, int64_t nt, int64_t ts, int64_t F, Consts<scalar_t> c, scalar_t* acc,
                   scalar_t* T_out, int32_t* last_out, int64_t* evaluated) {
  const int64_t P = ts * ts;
  std::vector<int64_t> eval_per_tile(nt, 0);
  at::parallel_for(0, nt, 1, [&](int64_t t0, int64_t t1) {
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t s = starts[t], n = counts[t];
      int64_t ev = 0;
      for (int64_t p = 0; p < P; ++p) {
        const scalar_t px = scalar_t(ox[t] + p % ts) + scalar_t(0.5);
        const scalar_t py = scalar_t(oy[t] + p / ts) + scalar_t(0.5);
        scalar_t* a_out = acc + (t * P + p) * F;
        for (int64_t f = 0; f < F; ++f) a_out[f] = 0;
        scalar_t T = 1;
        int32_t last = 0;
        for (int64_t k = 0; k < n; ++k) {
          const int64_t g = pairs[s + k];
          ++ev;
          const scalar_t dx = px - m2d[2 * g], dy = py - m2d[2 * g + 1];
          const scalar_t a = conic[3 * g], b = conic[3 * g + 1], cc = conic[3 * g + 2];
          const scalar_t sigma = scalar_t(0.5) * (a * dx * dx + cc * dy * dy) + b * dx * dy;
          if (!(sigma >= 0)) continue;
          const scalar_t raw = opac[g] * std::exp(-sigma);
          const scalar_t alpha = raw < c.max_alpha ? raw : c.max_alpha;
          if (!(alpha >= c.alpha_threshold)) continue;
          const scalar_t Tn = T * (1 - alpha);
          if (Tn <= c.transmittance_threshold) break;  // the ray stops before this pair
          const scalar_t w = alpha * T;
          const scalar_t* fg = feat + g * F;
          for (int64_t f = 0; f < F; ++f) a_out[f] += w * fg[f];
          T = Tn;
          last = int32_t(k + 1);
        }
        T_out[t * P + p] = T;
        last_out[t * P + p] = last;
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
                    const int64_t* pairs, const int64_t* starts, const int64_t* ox, const int64_t* oy, int64_t nt,
                    int64_t ts, int64_t F, Consts<scalar_t> c, const scalar_t* T_final, const int32_t* last_in,
                    const scalar_t* g_acc, const scalar_t* g_T, scalar_t* d_m2d, scalar_t* d_conic, scalar_t* d_opac,
                    scalar_t* d_feat) {
  const int64_t P = ts * ts;
  at::parallel_for(0, nt, 1, [&](int64_t t0, int64_t t1) {
    for (int64_t t = t0; t < t1; ++t) {
      const int64_t s = starts[t];
      for (int64_t p = 0; p < P; ++p) {
        const scalar_t px = scalar_t(ox[t] + p % ts) + scalar_t(0.5);
        const scalar_t py = scalar_t(oy[t] + p / ts) + scalar_t(0.5);
        const scalar_t* ga = g_acc + (t * P + p) * F;
        scalar_t T = T_final[t * P + p];
        scalar_t S = T * g_T[t * P + p];  // sum over later pairs of w_j G_j, plus T_out dL/dT_out
        for (int64_t k = int64_t(last_in[t * P + p]) - 1; k >= 0; --k) {
          const int64_t e = s + k, g = pairs[e];
          const scalar_t dx = px - m2d[2 * g], dy = py - m2d[2 * g + 1];
          const scalar_t a = conic[3 * g], b = conic[3 * g + 1], cc = conic[3 * g + 2];
          const scalar_t sigma = scalar_t(0.5) * (a * dx * dx + cc * dy * dy) + b * dx * dy;
          if (!(sigma >= 0)) continue;
          const scalar_t ex = std::exp(-sigma);
          const scalar_t raw = opac[g] * ex;
          const scalar_t alpha = raw < c.max_alpha ? raw : c.max_alpha;
          if (!(alpha >= c.alpha_threshold)) continue;
          const scalar_t one_minus = 1 - alpha;
          const scalar_t T_before = T / one_minus;
          const scalar_t w = alpha * T_before;
          const scalar_t* fg = feat + g * F;
          scalar_t G = 0;
          scalar_t* df = d_feat + e * F;
          for (int64_t f = 0; f < F; ++f) {
            G += ga[f] * fg[f];
            df[f] += w * ga[f];
          }
          const scalar_t d_a = T_before * G - S / one_minus;
          S += w * G;
          T = T_before;
          if (raw <= c.max_alpha) {  // through alpha = min(o exp(-sigma), MAX_ALPHA): unclamped only
            d_opac[e] += d_a * ex;
            const scalar_t d_sigma = -d_a * raw;
            d_conic[3 * e] += scalar_t(0.5) * d_sigma * dx * dx;
            d_conic[3 * e + 1] += d_sigma * dx * dy;
            d_conic[3 * e + 2] += scalar_t(0.5) * d_sigma * dy * dy;
            d_m2d[2 * e] += -d_sigma * (a * dx + b * dy);
            d_m2d[2 * e + 1] += -d_sigma * (cc * dy + b * dx);
          }
        }
      }
    }
  });
}

void check(const torch::Tensor& x, const char* name) {
  TORCH_CHECK(x.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(x.is_contiguous(), name, " must be contiguous");
}

}  // namespace

// (acc [nt,P,F], T [nt,P], last [nt,P] int32, evaluated pairs int64)
std::vector<torch::Tensor> composite_forward(torch::Tensor m2d, torch::Tensor conic, torch::Tensor opac,
                                             torch::Tensor feat, torch::Tensor pairs, torch::Tensor starts,
                                             torch::Tensor counts, torch::Tensor ox, torch::Tensor oy,
                                             int64_t tile_size, double alpha_threshold, double max_alpha,
                                             double transmittance_threshold) {
  for (auto* x : {&m2d, &conic, &opac, &feat, &pairs, &starts, &counts, &ox, &oy}) check(*x, "input");
  const int64_t nt = starts.size(0), P = tile_size * tile_size, F = feat.size(1);
  auto acc = torch::zeros({nt, P, F}, feat.options());
  auto T = torch::ones({nt, P}, feat.options());
  auto last = torch::zeros({nt, P}, feat.options().dtype(torch::kInt32));
  auto evaluated = torch::zeros({1}, feat.options().dtype(torch::kInt64));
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
std::vector<torch::Tensor> composite_backward(torch::Tensor m2d, torch::Tensor conic, torch::Tensor opac,
                                              torch::Tensor feat, torch::Tensor pairs, torch::Tensor starts,
                                              torch::Tensor ox, torch::Tensor oy, int64_t tile_size,
                                              double alpha_threshold, double max_alpha, double transmittance_threshold,
                                              torch::Tensor T_final, torch::Tensor last, torch::Tensor g_acc,
                                              torch::Tensor g_T) {
  for (auto* x : {&m2d, &conic, &opac, &feat, &pairs, &starts, &ox, &oy, &T_final, &last, &g_acc, &g_T})
    check(*x, "input");
  const int64_t nt = starts.size(0), F = feat.size(1), E = pairs.size(0);
  auto d_m2d = torch::zeros({E, 2}, feat.options());
  auto d_conic = torch::zeros({E, 3}, feat.options());
  auto d_opac = torch::zeros({E}, feat.options());
  auto d_feat = torch::zeros({E, F}, feat.options());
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

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("composite_forward", &composite_forward, "visionpad tile compositing, forward");
  m.def("composite_backward", &composite_backward, "visionpad tile compositing, backward");
}
