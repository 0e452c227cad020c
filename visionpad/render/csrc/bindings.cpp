// The compiled CPU path's Python module: stage 1 and 2 (project.cpp) and stage 3 (composite.cpp) of
// visionpad.render.rasterize. Only this file includes the Python bindings (the heavy header), so the kernels
// compile quickly and in parallel.
#include <torch/extension.h>

#include <vector>

std::vector<at::Tensor> project_forward(at::Tensor means, at::Tensor quats, at::Tensor scales, at::Tensor scene,
                                        at::Tensor viewmats, at::Tensor Ks, int64_t W, int64_t H, double near,
                                        double far, double eps2d, double margin, double quat_eps);
std::vector<at::Tensor> project_backward(at::Tensor means, at::Tensor quats, at::Tensor scales, at::Tensor scene,
                                         at::Tensor viewmats, at::Tensor Ks, at::Tensor start, at::Tensor view,
                                         int64_t W, int64_t H, double eps2d, double margin, double quat_eps,
                                         at::Tensor g_m2d, at::Tensor g_conic, at::Tensor g_z);
std::vector<at::Tensor> bin_forward(at::Tensor m2d, at::Tensor cov2d, at::Tensor opac, at::Tensor z, at::Tensor scene,
                                    at::Tensor view, int64_t W, int64_t H, int64_t ts, int64_t n_views,
                                    int64_t n_tiles, double alpha_threshold);
std::vector<at::Tensor> composite_forward(at::Tensor m2d, at::Tensor conic, at::Tensor opac, at::Tensor feat,
                                          at::Tensor pairs, at::Tensor starts, at::Tensor counts, at::Tensor ox,
                                          at::Tensor oy, int64_t tile_size, double alpha_threshold, double max_alpha,
                                          double transmittance_threshold);
std::vector<at::Tensor> composite_backward(at::Tensor m2d, at::Tensor conic, at::Tensor opac, at::Tensor feat,
                                           at::Tensor pairs, at::Tensor starts, at::Tensor ox, at::Tensor oy,
                                           int64_t tile_size, double alpha_threshold, double max_alpha,
                                           double transmittance_threshold, at::Tensor T_final, at::Tensor last,
                                           at::Tensor g_acc, at::Tensor g_T);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("project_forward", &project_forward, "visionpad EWA projection of the (camera, Gaussian) pairs, forward");
  m.def("project_backward", &project_backward, "visionpad EWA projection, backward");
  m.def("bin_forward", &bin_forward, "visionpad tile binning (tile, then depth order)");
  m.def("composite_forward", &composite_forward, "visionpad tile compositing, forward");
  m.def("composite_backward", &composite_backward, "visionpad tile compositing, backward");
}
