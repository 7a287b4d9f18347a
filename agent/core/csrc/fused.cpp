// Multi-tensor kernels of ATen that tch 0.24 does not bind (it skips ops that return nothing or
// take tensor lists in place): the fused Adam step of torch.optim.Adam(fused=True), foreach lerp
// for the soft updates, and a channels-last copy; and the switch of ATen's float32 products to
// oneDNN (agent/core/src/matmul.rs). A tch::Tensor wraps an `at::Tensor*`, which is
// what these functions take. Errors are caught and returned as a message (NULL on success).
#include <ATen/ATen.h>
#include <ATen/Context.h>

#include <optional>
#include <string>
#include <vector>

namespace {
thread_local std::string last_error;

std::vector<at::Tensor> list(at::Tensor** ts, int n) {
  std::vector<at::Tensor> v;
  v.reserve(n);
  for (int i = 0; i < n; ++i) v.push_back(*ts[i]);
  return v;
}

template <typename F>
const char* guarded(F f) {
  try {
    f();
    return nullptr;
  } catch (const std::exception& e) {
    last_error = e.what();
    return last_error.c_str();
  }
}
}  // namespace

extern "C" {

// One fused Adam step (no weight decay, no amsgrad) over n parameters. `step` is a float scalar
// tensor holding the step number t (already incremented) that the bias corrections use; when
// `found_inf` is not NULL and holds a non-zero value the kernel leaves every tensor unchanged.
const char* cp3er_fused_adam(at::Tensor** params, at::Tensor** grads, at::Tensor** exp_avgs,
                             at::Tensor** exp_avg_sqs, int n, at::Tensor* step, double lr,
                             double beta1, double beta2, double eps, at::Tensor* found_inf) {
  return guarded([&] {
    auto p = list(params, n), g = list(grads, n), m = list(exp_avgs, n), v = list(exp_avg_sqs, n);
    std::vector<at::Tensor> steps(n, *step);
    std::vector<at::Tensor> none;
    std::optional<at::Tensor> fi;
    if (found_inf != nullptr) fi = *found_inf;
    at::_fused_adam_(p, g, m, v, none, steps, lr, beta1, beta2, 0.0, eps, false, false,
                     std::nullopt, fi);
  });
}

// targets[i] <- targets[i] + weight * (sources[i] - targets[i]) for every i.
const char* cp3er_foreach_lerp(at::Tensor** targets, at::Tensor** sources, int n, double weight) {
  return guarded([&] {
    auto t = list(targets, n), s = list(sources, n);
    at::_foreach_lerp_(t, s, at::Scalar(weight));
  });
}

// A channels-last copy of a 4-d tensor, written to *out (a new at::Tensor owned by the caller).
const char* cp3er_channels_last(at::Tensor* x, at::Tensor** out) {
  return guarded([&] { *out = new at::Tensor(x->contiguous(at::MemoryFormat::ChannelsLast)); });
}

// 1 when `x` is laid out channels-last, else 0.
int cp3er_is_channels_last(at::Tensor* x) {
  return x->is_contiguous(at::MemoryFormat::ChannelsLast) ? 1 : 0;
}

// ATen's float32 precision for oneDNN's matmul, as PyTorch's
// torch.backends.mkldnn.matmul.fp32_precision sets it: "none" (the default: float32 products go
// to MKL's sgemm) or "bf16" (they go to oneDNN's matmul, which may compute them in bfloat16 where
// the CPU has a kernel for that).
const char* cp3er_set_onednn_matmul_precision(const char* precision) {
  return guarded([&] {
    at::globalContext().setFloat32Precision(at::Float32Backend::MKLDNN, at::Float32Op::MATMUL,
                                            at::str2precision(precision));
  });
}

// 1 when this libtorch was built with oneDNN (MKLDNN), else 0.
int cp3er_has_onednn() { return at::hasMKLDNN() ? 1 : 0; }
}
