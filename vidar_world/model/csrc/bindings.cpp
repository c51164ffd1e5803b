// The project's CPU kernels as one extension (vidar_world/model/fused.py builds and loads it).
#include <torch/extension.h>

#include <vector>

torch::Tensor deform_sample_forward(torch::Tensor value, torch::Tensor shapes, torch::Tensor starts, torch::Tensor ref,
                                    torch::Tensor off, torch::Tensor scale, torch::Tensor w, torch::Tensor mask);
std::vector<torch::Tensor> deform_sample_backward(torch::Tensor grad_out, torch::Tensor value, torch::Tensor shapes,
                                                  torch::Tensor starts, torch::Tensor ref, torch::Tensor off,
                                                  torch::Tensor scale, torch::Tensor w, torch::Tensor mask,
                                                  bool need_ref);
std::vector<torch::Tensor> latent_render_forward(torch::Tensor x, torch::Tensor idx, torch::Tensor wt,
                                                 torch::Tensor nearer, double eps);
torch::Tensor latent_render_backward(torch::Tensor gP, torch::Tensor gR, torch::Tensor x, torch::Tensor idx,
                                     torch::Tensor wt, torch::Tensor nearer, torch::Tensor P, torch::Tensor R,
                                     double eps);
std::vector<torch::Tensor> ray_argmax(torch::Tensor logits, torch::Tensor start, torch::Tensor delta,
                                      torch::Tensor count, int64_t window);

std::vector<torch::Tensor> add_layer_norm_forward(torch::Tensor x, torch::Tensor r, torch::Tensor gamma,
                                                  torch::Tensor beta, double eps);
std::vector<torch::Tensor> add_layer_norm_backward(torch::Tensor dy, torch::Tensor x, torch::Tensor r,
                                                   torch::Tensor gamma, torch::Tensor mean, torch::Tensor rstd);

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("deform_sample_forward", &deform_sample_forward, "fused deformable sampling, forward");
  m.def("deform_sample_backward", &deform_sample_backward, "fused deformable sampling, backward");
  m.def("latent_render_forward", &latent_render_forward, "latent rendering P and R, forward");
  m.def("ray_argmax", &ray_argmax, "argmax of a logits volume along fixed rays");
  m.def("add_layer_norm_forward", &add_layer_norm_forward, "LayerNorm(x + r), forward");
  m.def("add_layer_norm_backward", &add_layer_norm_backward, "LayerNorm(x + r), backward");
  m.def("latent_render_backward", &latent_render_backward, "latent rendering P and R, backward");
}
