// Stages 1 and 2 of visionpad.render.rasterize (project, bin_to_tiles) for the compiled CPU path.
//
// Why hand-written: in PyTorch these stages are ~60 small ops over the (camera, Gaussian) pairs (3x3 batched
// matrix products, gathers, two sorts) plus their autograd, which at small image sizes cost more than the
// compositing itself (benchmarks/RESULTS.md, table 7); here each Gaussian is one pass over its cameras. The math
// is rasterize.project / projection.project_ewa / bin_to_tiles exactly (same constants, same pair order, same
// stable depth order, same tile rule); tests/render/test_compiled.py compares both stages with the PyTorch ones,
// forward and backward, and tests/render/test_rasterize.py runs every rasterizer case through this path.
//
// Pair order: Gaussian-major, cameras in order (as the PyTorch path's repeat_interleave / repeat), so the stable
// depth sort breaks ties the same way. Backward: a Gaussian's pairs are contiguous, so each Gaussian sums its
// own pairs' gradients (parallel over Gaussians, no atomics, deterministic).
#include <ATen/ATen.h>
#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <numeric>
#include <vector>

namespace {

template <typename T>
struct Cam {  // one camera of one scene: rotation R (row-major), translation t, intrinsics
  T R[9], t[3], fx, fy, cx, cy, lim_xp, lim_xn, lim_yp, lim_yn;
};

template <typename T>
Cam<T> camera(const T* viewmat, const T* K, int64_t W, int64_t H, T margin) {
  Cam<T> c;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) c.R[3 * i + j] = viewmat[4 * i + j];
    c.t[i] = viewmat[4 * i + 3];
  }
  c.fx = K[0];
  c.fy = K[4];
  c.cx = K[2];
  c.cy = K[5];
  const T tan_fovx = T(0.5) * T(W) / c.fx, tan_fovy = T(0.5) * T(H) / c.fy;
  c.lim_xp = (T(W) - c.cx) / c.fx + margin * tan_fovx;
  c.lim_xn = c.cx / c.fx + margin * tan_fovx;
  c.lim_yp = (T(H) - c.cy) / c.fy + margin * tan_fovy;
  c.lim_yn = c.cy / c.fy + margin * tan_fovy;
  return c;
}

// Normalised quaternion qn, r = 1 / sqrt(max(|q|^2, eps)), rotation matrix R(qn) (projection.quat_to_rotmat)
template <typename T>
void rotation(const T* q, T quat_eps, T* qn, T& r, T* R) {
  const T n2 = q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3];
  r = T(1) / std::sqrt(n2 > quat_eps ? n2 : quat_eps);
  for (int i = 0; i < 4; ++i) qn[i] = q[i] * r;
  const T w = qn[0], x = qn[1], y = qn[2], z = qn[3];
  R[0] = 1 - 2 * (y * y + z * z); R[1] = 2 * (x * y - w * z);     R[2] = 2 * (x * z + w * y);
  R[3] = 2 * (x * y + w * z);     R[4] = 1 - 2 * (x * x + z * z); R[5] = 2 * (y * z - w * x);
  R[6] = 2 * (x * z - w * y);     R[7] = 2 * (y * z + w * x);     R[8] = 1 - 2 * (x * x + y * y);
}

// Sigma = (R S)(R S)^T with M = R S (columns of R scaled)
template <typename T>
void covariance(const T* R, const T* s, T* M, T* Sig) {
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j) M[3 * i + j] = R[3 * i + j] * s[j];
  for (int i = 0; i < 3; ++i)
    for (int j = 0; j < 3; ++j)
      Sig[3 * i + j] = M[3 * i] * M[3 * j] + M[3 * i + 1] * M[3 * j + 1] + M[3 * i + 2] * M[3 * j + 2];
}

// One Gaussian's rotation and world covariance
template <typename T>
struct Gauss {
  T qn[4], r, R[9], M[9], Sig[9];
};

template <typename T>
Gauss<T> gaussian(const T* q, const T* s, T quat_eps) {
  Gauss<T> g;
  rotation(q, quat_eps, g.qn, g.r, g.R);
  covariance(g.R, s, g.M, g.Sig);
  return g;
}

template <typename T>
void cam_point(const Cam<T>& c, const T* p, T* pc) {
  for (int i = 0; i < 3; ++i) pc[i] = c.R[3 * i] * p[0] + c.R[3 * i + 1] * p[1] + c.R[3 * i + 2] * p[2] + c.t[i];
}

// The EWA projection of one pair (projection.project_ewa): A = J R_cam (2x3), cov2d = A Sigma A^T + eps2d I,
// its conic (inverse) and the 2D mean. ux, uy: the clamped x/z, y/z; cx_ok, cy_ok: not clamped.
template <typename T>
struct Pair {
  T x, y, z, ux, uy, J00, J02, J11, J12, A[6], cov[3], det, conic[3], m[2];
  bool cx_ok, cy_ok;
};

template <typename T>
void project_pair(const Cam<T>& c, const T* pc, const T* Sig, T eps2d, Pair<T>& q) {
  q.x = pc[0]; q.y = pc[1]; q.z = pc[2];
  const T z = q.z, u = q.x / z, v = q.y / z;
  q.ux = std::max(std::min(u, c.lim_xp), -c.lim_xn);
  q.uy = std::max(std::min(v, c.lim_yp), -c.lim_yn);
  q.cx_ok = u < c.lim_xp && u > -c.lim_xn;
  q.cy_ok = v < c.lim_yp && v > -c.lim_yn;
  const T tx = z * q.ux, ty = z * q.uy;
  q.J00 = c.fx / z;
  q.J02 = -c.fx * tx / (z * z);
  q.J11 = c.fy / z;
  q.J12 = -c.fy * ty / (z * z);
  for (int j = 0; j < 3; ++j) {
    q.A[j] = q.J00 * c.R[j] + q.J02 * c.R[6 + j];
    q.A[3 + j] = q.J11 * c.R[3 + j] + q.J12 * c.R[6 + j];
  }
  T AS[6];  // A Sigma
  for (int i = 0; i < 2; ++i)
    for (int j = 0; j < 3; ++j)
      AS[3 * i + j] = q.A[3 * i] * Sig[j] + q.A[3 * i + 1] * Sig[3 + j] + q.A[3 * i + 2] * Sig[6 + j];
  q.cov[0] = AS[0] * q.A[0] + AS[1] * q.A[1] + AS[2] * q.A[2] + eps2d;
  q.cov[1] = AS[0] * q.A[3] + AS[1] * q.A[4] + AS[2] * q.A[5];
  q.cov[2] = AS[3] * q.A[3] + AS[4] * q.A[4] + AS[5] * q.A[5] + eps2d;
  q.det = q.cov[0] * q.cov[2] - q.cov[1] * q.cov[1];  // >= eps2d^2 > 0
  q.conic[0] = q.cov[2] / q.det;
  q.conic[1] = -q.cov[1] / q.det;
  q.conic[2] = q.cov[0] / q.det;
  q.m[0] = c.fx * q.x / z + c.cx;
  q.m[1] = c.fy * q.y / z + c.cy;
}

template <typename T>
std::vector<Cam<T>> cameras(const at::Tensor& viewmats, const at::Tensor& Ks, int64_t W, int64_t H, double margin) {
  const int64_t BV = viewmats.size(0) * viewmats.size(1);
  const T* vm = viewmats.data_ptr<T>();
  const T* k = Ks.data_ptr<T>();
  std::vector<Cam<T>> cams(BV);
  for (int64_t i = 0; i < BV; ++i) cams[i] = camera<T>(vm + 16 * i, k + 9 * i, W, H, T(margin));
  return cams;
}

void check(const at::Tensor& x, const char* name) {
  TORCH_CHECK(x.device().is_cpu(), name, " must be a CPU tensor");
  TORCH_CHECK(x.is_contiguous(), name, " must be contiguous");
}

}  // namespace

// Stage 1, forward. means/quats/scales [G,*] (the usable Gaussians), scene [G] (int64), viewmats [B,V,4,4],
// Ks [B,V,3,3]. Returns (gauss [M] int64 index into the G, view [M] int64, start [G+1] int64 first pair of each
// Gaussian, m2d [M,2], cov2d [M,2,2], conic [M,3], z [M]) for the pairs with near < z < far.
std::vector<at::Tensor> project_forward(at::Tensor means, at::Tensor quats, at::Tensor scales, at::Tensor scene,
                                        at::Tensor viewmats, at::Tensor Ks, int64_t W, int64_t H, double near,
                                        double far, double eps2d, double margin, double quat_eps) {
  for (auto* x : {&means, &quats, &scales, &scene, &viewmats, &Ks}) check(*x, "input");
  const int64_t G = means.size(0), V = viewmats.size(1);
  auto opt = means.options();
  auto start = at::zeros({G + 1}, opt.dtype(at::kLong));
  std::vector<at::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_forward", [&] {
    using T = scalar_t;
    const auto cams = cameras<T>(viewmats, Ks, W, H, margin);
    const T* mp = means.data_ptr<T>();
    const int64_t* sc = scene.data_ptr<int64_t>();
    int64_t* st = start.data_ptr<int64_t>();
    // pass 1: which cameras see each Gaussian in front (z strictly inside (near, far); NaN is not)
    std::vector<uint8_t> front(G * V);
    at::parallel_for(0, G, 256, [&](int64_t g0, int64_t g1) {
      for (int64_t g = g0; g < g1; ++g)
        for (int64_t v = 0; v < V; ++v) {
          const Cam<T>& c = cams[sc[g] * V + v];
          T pc[3];
          cam_point(c, mp + 3 * g, pc);
          front[g * V + v] = pc[2] > T(near) && pc[2] < T(far);
          st[g + 1] += front[g * V + v];
        }
    });
    for (int64_t g = 0; g < G; ++g) st[g + 1] += st[g];
    const int64_t M = st[G];
    auto gauss = at::empty({M}, opt.dtype(at::kLong)), view = at::empty({M}, opt.dtype(at::kLong));
    auto m2d = at::empty({M, 2}, opt), cov2d = at::empty({M, 2, 2}, opt), conic = at::empty({M, 3}, opt);
    auto z = at::empty({M}, opt);
    const T* qp = quats.data_ptr<T>();
    const T* sp = scales.data_ptr<T>();
    int64_t* gp = gauss.data_ptr<int64_t>();
    int64_t* vp = view.data_ptr<int64_t>();
    T* m2p = m2d.data_ptr<T>();
    T* cvp = cov2d.data_ptr<T>();
    T* cnp = conic.data_ptr<T>();
    T* zp = z.data_ptr<T>();
    at::parallel_for(0, G, 256, [&](int64_t g0, int64_t g1) {
      for (int64_t g = g0; g < g1; ++g) {
        if (st[g + 1] == st[g]) continue;
        const Gauss<T> ga = gaussian(qp + 4 * g, sp + 3 * g, T(quat_eps));
        int64_t k = st[g];
        for (int64_t v = 0; v < V; ++v) {
          if (!front[g * V + v]) continue;
          const Cam<T>& c = cams[sc[g] * V + v];
          T pc[3];
          cam_point(c, mp + 3 * g, pc);
          Pair<T> q;
          project_pair(c, pc, ga.Sig, T(eps2d), q);
          gp[k] = g;
          vp[k] = v;
          m2p[2 * k] = q.m[0]; m2p[2 * k + 1] = q.m[1];
          cvp[4 * k] = q.cov[0]; cvp[4 * k + 1] = q.cov[1]; cvp[4 * k + 2] = q.cov[1]; cvp[4 * k + 3] = q.cov[2];
          for (int i = 0; i < 3; ++i) cnp[3 * k + i] = q.conic[i];
          zp[k] = q.z;
          ++k;
        }
      }
    });
    out = {gauss, view, start, m2d, cov2d, conic, z};
  });
  return out;
}

// Stage 1, backward: the gradients of (m2d [M,2], conic [M,3], z [M]) -> (means [G,3], quats [G,4], scales [G,3]).
//
// Per pair, with Sigma the world covariance, A = J R_cam and cov = A Sigma A^T + eps2d I:
//   dL/dcov = -conic dL/dconic conic (symmetric forms: the off-diagonal gradient split over both entries),
//   dL/dSigma += A^T dL/dcov A,  dL/dA = 2 dL/dcov A Sigma,  dL/dJ = dL/dA R_cam^T,
//   J = [[fx/z, 0, -fx tx/z^2], [0, fy/z, -fy ty/z^2]] with tx = z clamp(x/z) (tx = x unclamped; z * const
//   clamped), m2d = (fx x/z + cx, fy y/z + cy); then dL/dmean += R_cam^T dL/dp_cam.
// Per Gaussian: Sigma = M M^T, M = R(qn) diag(s): dL/dM = 2 dL/dSigma M, dL/ds_j = sum_i dL/dM_ij R_ij,
//   dL/dR_ij = dL/dM_ij s_j, through R(qn) and qn = q r: dL/dq = r (dL/dqn - qn (qn . dL/dqn)) where |q|^2 > eps,
//   r dL/dqn where the norm was floored.
std::vector<at::Tensor> project_backward(at::Tensor means, at::Tensor quats, at::Tensor scales, at::Tensor scene,
                                         at::Tensor viewmats, at::Tensor Ks, at::Tensor start, at::Tensor view,
                                         int64_t W, int64_t H, double eps2d, double margin, double quat_eps,
                                         at::Tensor g_m2d, at::Tensor g_conic, at::Tensor g_z) {
  for (auto* x : {&means, &quats, &scales, &scene, &viewmats, &Ks, &start, &view, &g_m2d, &g_conic, &g_z})
    check(*x, "input");
  const int64_t G = means.size(0), V = viewmats.size(1);
  auto d_means = at::zeros_like(means), d_quats = at::zeros_like(quats), d_scales = at::zeros_like(scales);
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "project_backward", [&] {
    using T = scalar_t;
    const auto cams = cameras<T>(viewmats, Ks, W, H, margin);
    const T *mp = means.data_ptr<T>(), *qp = quats.data_ptr<T>(), *sp = scales.data_ptr<T>();
    const T *gm = g_m2d.data_ptr<T>(), *gc = g_conic.data_ptr<T>(), *gz = g_z.data_ptr<T>();
    const int64_t *sc = scene.data_ptr<int64_t>(), *st = start.data_ptr<int64_t>(), *vw = view.data_ptr<int64_t>();
    T *dm = d_means.data_ptr<T>(), *dq = d_quats.data_ptr<T>(), *ds = d_scales.data_ptr<T>();
    at::parallel_for(0, G, 256, [&](int64_t g0, int64_t g1) {
      for (int64_t g = g0; g < g1; ++g) {
        if (st[g + 1] == st[g]) continue;
        const Gauss<T> ga = gaussian(qp + 4 * g, sp + 3 * g, T(quat_eps));
        const T *qn = ga.qn, r = ga.r, *R = ga.R, *Mm = ga.M, *Sig = ga.Sig;
        T dSig[9] = {0, 0, 0, 0, 0, 0, 0, 0, 0}, dp[3] = {0, 0, 0};
        for (int64_t k = st[g]; k < st[g + 1]; ++k) {
          const Cam<T>& c = cams[sc[g] * V + vw[k]];
          T pc[3];
          cam_point(c, mp + 3 * g, pc);
          Pair<T> q;
          project_pair(c, pc, Sig, T(eps2d), q);
          // dL/dcov (2x2 symmetric [[c0, c1], [c1, c2]]) = -Inv S Inv, S = [[gA, gB/2], [gB/2, gC]]
          const T A = q.conic[0], B = q.conic[1], C = q.conic[2];
          const T sA = gc[3 * k], sB = T(0.5) * gc[3 * k + 1], sC = gc[3 * k + 2];
          const T SI00 = sA * A + sB * B, SI01 = sA * B + sB * C, SI10 = sB * A + sC * B, SI11 = sB * B + sC * C;
          const T c0 = -(A * SI00 + B * SI10), c1 = -(A * SI01 + B * SI11), c2 = -(B * SI01 + C * SI11);
          const T Gc[4] = {c0, c1, c1, c2};
          // dL/dSigma += A^T Gc A
          T GA[6];  // Gc A (2x3)
          for (int j = 0; j < 3; ++j) {
            GA[j] = Gc[0] * q.A[j] + Gc[1] * q.A[3 + j];
            GA[3 + j] = Gc[2] * q.A[j] + Gc[3] * q.A[3 + j];
          }
          for (int i = 0; i < 3; ++i)
            for (int j = 0; j < 3; ++j) dSig[3 * i + j] += q.A[i] * GA[j] + q.A[3 + i] * GA[3 + j];
          // dL/dA = 2 Gc A Sigma; dL/dJ = dL/dA R_cam^T (only J00, J02, J11, J12 are variables)
          T dA[6];
          for (int i = 0; i < 2; ++i)
            for (int j = 0; j < 3; ++j)
              dA[3 * i + j] = 2 * (GA[3 * i] * Sig[j] + GA[3 * i + 1] * Sig[3 + j] + GA[3 * i + 2] * Sig[6 + j]);
          const T dJ00 = dA[0] * c.R[0] + dA[1] * c.R[1] + dA[2] * c.R[2];
          const T dJ02 = dA[0] * c.R[6] + dA[1] * c.R[7] + dA[2] * c.R[8];
          const T dJ11 = dA[3] * c.R[3] + dA[4] * c.R[4] + dA[5] * c.R[5];
          const T dJ12 = dA[3] * c.R[6] + dA[4] * c.R[7] + dA[5] * c.R[8];
          const T z = q.z, z2 = z * z, z3 = z2 * z, tx = z * q.ux, ty = z * q.uy;
          T dx = 0, dy = 0, dz = gz[k];
          dz += -dJ00 * c.fx / z2 - dJ11 * c.fy / z2 + dJ02 * 2 * c.fx * tx / z3 + dJ12 * 2 * c.fy * ty / z3;
          const T dtx = -dJ02 * c.fx / z2, dty = -dJ12 * c.fy / z2;  // dL/dtx, dL/dty
          if (q.cx_ok) dx += dtx; else dz += dtx * q.ux;
          if (q.cy_ok) dy += dty; else dz += dty * q.uy;
          const T gmx = gm[2 * k], gmy = gm[2 * k + 1];
          dx += gmx * c.fx / z;
          dy += gmy * c.fy / z;
          dz += -gmx * c.fx * q.x / z2 - gmy * c.fy * q.y / z2;
          for (int j = 0; j < 3; ++j) dp[j] += c.R[j] * dx + c.R[3 + j] * dy + c.R[6 + j] * dz;
        }
        for (int j = 0; j < 3; ++j) dm[3 * g + j] = dp[j];
        // Sigma = M M^T: dL/dM = (dSig + dSig^T) M
        T dM[9], dR[9];
        const T* s = sp + 3 * g;
        for (int i = 0; i < 3; ++i)
          for (int j = 0; j < 3; ++j) {
            T acc = 0;
            for (int k = 0; k < 3; ++k) acc += (dSig[3 * i + k] + dSig[3 * k + i]) * Mm[3 * k + j];
            dM[3 * i + j] = acc;
          }
        for (int j = 0; j < 3; ++j) {
          T acc = 0;
          for (int i = 0; i < 3; ++i) {
            acc += dM[3 * i + j] * R[3 * i + j];
            dR[3 * i + j] = dM[3 * i + j] * s[j];
          }
          ds[3 * g + j] = acc;
        }
        const T w = qn[0], x = qn[1], y = qn[2], zq = qn[3];
        T dqn[4];
        dqn[0] = 2 * (-zq * dR[1] + y * dR[2] + zq * dR[3] - x * dR[5] - y * dR[6] + x * dR[7]);
        dqn[1] = 2 * (y * dR[1] + zq * dR[2] + y * dR[3] - 2 * x * dR[4] - w * dR[5] + zq * dR[6] + w * dR[7] -
                      2 * x * dR[8]);
        dqn[2] = 2 * (-2 * y * dR[0] + x * dR[1] + w * dR[2] + x * dR[3] + zq * dR[5] - w * dR[6] + zq * dR[7] -
                      2 * y * dR[8]);
        dqn[3] = 2 * (-2 * zq * dR[0] - w * dR[1] + x * dR[2] + w * dR[3] - 2 * zq * dR[4] + y * dR[5] + x * dR[6] +
                      y * dR[7]);
        const T* qg = qp + 4 * g;
        const T n2 = qg[0] * qg[0] + qg[1] * qg[1] + qg[2] * qg[2] + qg[3] * qg[3];
        const T dot = n2 > T(quat_eps) ? qn[0] * dqn[0] + qn[1] * dqn[1] + qn[2] * dqn[2] + qn[3] * dqn[3] : T(0);
        for (int i = 0; i < 4; ++i) dq[4 * g + i] = r * (dqn[i] - qn[i] * dot);
      }
    });
  });
  return {d_means, d_quats, d_scales};
}

// Stage 2 (bin_to_tiles): m2d [M,2], cov2d [M,2,2], opac [M], z [M], scene and view [M] int64. A pair touches the
// tiles of the pixels whose sample point (i + 0.5) lies within its opacity-aware extent sqrt(2 ln(o / 1/255))
// standard deviations; entries sorted by tile id, then by depth (a stable depth sort: ties by pair index).
// Returns (pairs [E], active [nt], counts [nt], starts [nt], visible [1]) as rasterize.Tiles.
std::vector<at::Tensor> bin_forward(at::Tensor m2d, at::Tensor cov2d, at::Tensor opac, at::Tensor z, at::Tensor scene,
                                    at::Tensor view, int64_t W, int64_t H, int64_t ts, int64_t n_views,
                                    int64_t n_tiles, double alpha_threshold) {
  for (auto* x : {&m2d, &cov2d, &opac, &z, &scene, &view}) check(*x, "input");
  const int64_t M = m2d.size(0), tiles_x = (W + ts - 1) / ts, tiles_y = (H + ts - 1) / ts;
  auto lopt = m2d.options().dtype(at::kLong);
  std::vector<at::Tensor> out;
  AT_DISPATCH_FLOATING_TYPES(m2d.scalar_type(), "bin_forward", [&] {
    using T = scalar_t;
    const T *mp = m2d.data_ptr<T>(), *cp = cov2d.data_ptr<T>(), *op = opac.data_ptr<T>(), *zp = z.data_ptr<T>();
    const int64_t *sc = scene.data_ptr<int64_t>(), *vw = view.data_ptr<int64_t>();
    std::vector<int64_t> rect(4 * M);  // tx0, tx1, ty0, ty1
    std::vector<int64_t> order;
    order.reserve(M);
    const T thr = T(alpha_threshold);
    for (int64_t k = 0; k < M; ++k) {
      const T o = op[k] > thr ? op[k] : thr;
      const T ext = std::sqrt(T(2) * std::log(o / thr));
      const T rx = std::ceil(ext * std::sqrt(cp[4 * k])), ry = std::ceil(ext * std::sqrt(cp[4 * k + 3]));
      const T ix0 = std::ceil(mp[2 * k] - rx - T(0.5)), ix1 = std::floor(mp[2 * k] + rx - T(0.5));
      const T iy0 = std::ceil(mp[2 * k + 1] - ry - T(0.5)), iy1 = std::floor(mp[2 * k + 1] + ry - T(0.5));
      const bool on = ix1 >= 0 && ix0 <= T(W - 1) && iy1 >= 0 && iy0 <= T(H - 1) && ix1 >= ix0 && iy1 >= iy0;
      if (!on) continue;
      auto tile = [&](T i, int64_t n) { return int64_t(std::floor(std::min(std::max(i, T(0)), T(n - 1)) / T(ts))); };
      rect[4 * k] = tile(ix0, W);
      rect[4 * k + 1] = tile(ix1, W);
      rect[4 * k + 2] = tile(iy0, H);
      rect[4 * k + 3] = tile(iy1, H);
      order.push_back(k);
    }
    std::stable_sort(order.begin(), order.end(), [&](int64_t a, int64_t b) { return zp[a] < zp[b]; });
    // counting sort by tile id: entries of a tile keep the depth order
    std::vector<int64_t> count(n_tiles + 1, 0);
    auto for_tiles = [&](int64_t k, auto&& fn) {
      const int64_t base = (sc[k] * n_views + vw[k]) * tiles_y;
      for (int64_t ty = rect[4 * k + 2]; ty <= rect[4 * k + 3]; ++ty)
        for (int64_t tx = rect[4 * k]; tx <= rect[4 * k + 1]; ++tx) fn((base + ty) * tiles_x + tx);
    };
    for (int64_t k : order) for_tiles(k, [&](int64_t id) { ++count[id + 1]; });
    int64_t nt = 0;
    for (int64_t i = 0; i < n_tiles; ++i) nt += count[i + 1] > 0;
    std::vector<int64_t> offset(count);
    for (int64_t i = 0; i < n_tiles; ++i) offset[i + 1] += offset[i];
    const int64_t E = offset[n_tiles];
    auto pairs = at::empty({E}, lopt), active = at::empty({nt}, lopt), counts = at::empty({nt}, lopt);
    auto starts = at::empty({nt}, lopt), visible = at::full({1}, int64_t(order.size()), lopt);
    int64_t* pp = pairs.data_ptr<int64_t>();
    std::vector<int64_t> fill(offset.begin(), offset.end() - 1);
    for (int64_t k : order) for_tiles(k, [&](int64_t id) { pp[fill[id]++] = k; });
    int64_t *ap = active.data_ptr<int64_t>(), *cn = counts.data_ptr<int64_t>(), *sp = starts.data_ptr<int64_t>();
    for (int64_t i = 0, j = 0; i < n_tiles; ++i)
      if (count[i + 1] > 0) {
        ap[j] = i;
        cn[j] = count[i + 1];
        sp[j] = offset[i];
        ++j;
      }
    out = {pairs, active, counts, starts, visible};
  });
  return out;
}
