// jpanocal: a stride-1 2-d convolution (NHWC activations, HWIO kernel, float32) and its
// two derivatives as XLA FFI handlers, backed by oneDNN (jpanocal/models/onednn.py builds
// and registers this file; see that module's docstring for why and how).
//
// Each handler wraps the XLA buffers in oneDNN memory objects without copying. Activations
// stay NHWC (oneDNN's brgemm kernels read it directly); only the small kernel is reordered
// between HWIO and the layout the primitive chose. Primitives are created once per shape
// and cached. oneDNN runs on its own OpenMP team; executions are serialised by one mutex
// (JpanocalSetSerial(0) lifts it), so that two XLA threads never run two OpenMP teams on
// the same cores at once.
#include <array>
#include <cstdint>
#include <map>
#include <memory>
#include <mutex>
#include <tuple>
#include <vector>

#include "oneapi/dnnl/dnnl.hpp"
#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;
using dnnl::memory;
using tag = dnnl::memory::format_tag;
using dt = dnnl::memory::data_type;

namespace {

dnnl::engine& engine() {
  static dnnl::engine eng(dnnl::engine::kind::cpu, 0);
  return eng;
}

// n, h, w, ci, co, kh, kw, pad_top, pad_bottom, pad_left, pad_right
using Key = std::array<int64_t, 11>;

struct Geometry {
  memory::dims src, wei, dst, strides, pad_l, pad_r;
  explicit Geometry(const Key& k) {
    int64_t n = k[0], h = k[1], w = k[2], ci = k[3], co = k[4], kh = k[5], kw = k[6];
    int64_t ho = h + k[7] + k[8] - kh + 1, wo = w + k[9] + k[10] - kw + 1;
    src = {n, ci, h, w};
    wei = {co, ci, kh, kw};
    dst = {n, co, ho, wo};
    strides = {1, 1};
    pad_l = {k[7], k[9]};
    pad_r = {k[8], k[10]};
  }
};

dnnl::primitive_attr user_scratchpad() {
  dnnl::primitive_attr attr;
  attr.set_scratchpad_mode(dnnl::scratchpad_mode::user);
  return attr;
}

dnnl::convolution_forward::primitive_desc fwd_pd(const Geometry& g) {
  return dnnl::convolution_forward::primitive_desc(
      engine(), dnnl::prop_kind::forward_training, dnnl::algorithm::convolution_direct,
      memory::desc(g.src, dt::f32, tag::nhwc), memory::desc(g.wei, dt::f32, tag::any),
      memory::desc(g.dst, dt::f32, tag::nhwc), g.strides, g.pad_l, g.pad_r,
      user_scratchpad());
}

struct Fwd {
  dnnl::convolution_forward::primitive_desc pd;
  dnnl::convolution_forward prim;
  dnnl::reorder wei_reorder;  // hwio -> pd's weights layout (empty if equal)
  bool reorder;
  explicit Fwd(const Key& k) {
    Geometry g(k);
    pd = fwd_pd(g);
    prim = dnnl::convolution_forward(pd);
    memory::desc user(g.wei, dt::f32, tag::hwio);
    reorder = user != pd.weights_desc();
    if (reorder) wei_reorder = dnnl::reorder(dnnl::reorder::primitive_desc(engine(), user, engine(), pd.weights_desc()));
  }
};

struct BwdData {
  dnnl::convolution_backward_data::primitive_desc pd;
  dnnl::convolution_backward_data prim;
  dnnl::reorder wei_reorder;
  bool reorder;
  explicit BwdData(const Key& k) {
    Geometry g(k);
    auto hint = fwd_pd(g);
    pd = dnnl::convolution_backward_data::primitive_desc(
        engine(), dnnl::algorithm::convolution_direct, memory::desc(g.src, dt::f32, tag::nhwc),
        memory::desc(g.wei, dt::f32, tag::any), memory::desc(g.dst, dt::f32, tag::nhwc),
        g.strides, g.pad_l, g.pad_r, hint, user_scratchpad());
    prim = dnnl::convolution_backward_data(pd);
    memory::desc user(g.wei, dt::f32, tag::hwio);
    reorder = user != pd.weights_desc();
    if (reorder) wei_reorder = dnnl::reorder(dnnl::reorder::primitive_desc(engine(), user, engine(), pd.weights_desc()));
  }
};

struct BwdWeights {
  dnnl::convolution_backward_weights::primitive_desc pd;
  dnnl::convolution_backward_weights prim;
  dnnl::reorder wei_reorder;  // pd's diff-weights layout -> hwio
  bool reorder;
  explicit BwdWeights(const Key& k) {
    Geometry g(k);
    auto hint = fwd_pd(g);
    pd = dnnl::convolution_backward_weights::primitive_desc(
        engine(), dnnl::algorithm::convolution_direct, memory::desc(g.src, dt::f32, tag::nhwc),
        memory::desc(g.wei, dt::f32, tag::any), memory::desc(g.dst, dt::f32, tag::nhwc),
        g.strides, g.pad_l, g.pad_r, hint, user_scratchpad());
    prim = dnnl::convolution_backward_weights(pd);
    memory::desc user(g.wei, dt::f32, tag::hwio);
    reorder = user != pd.diff_weights_desc();
    if (reorder) wei_reorder = dnnl::reorder(dnnl::reorder::primitive_desc(engine(), pd.diff_weights_desc(), engine(), user));
  }
};

template <typename T>
std::shared_ptr<T> cached(const Key& k) {
  static std::mutex mu;
  static std::map<Key, std::shared_ptr<T>> cache;
  std::lock_guard<std::mutex> lock(mu);
  auto it = cache.find(k);
  if (it != cache.end()) return it->second;
  auto p = std::make_shared<T>(k);
  cache.emplace(k, p);
  return p;
}

memory scratch_for(const dnnl::primitive_desc_base& pd, std::vector<char>& buf) {
  auto d = pd.scratchpad_desc();
  buf.resize(d.get_size() + 64);
  return memory(d, engine(), buf.data());
}

Key make_key(ffi::AnyBuffer::Dimensions xd, int64_t co, int64_t kh, int64_t kw, int64_t pt,
             int64_t pb, int64_t pl, int64_t pr) {
  return Key{xd[0], xd[1], xd[2], xd[3], co, kh, kw, pt, pb, pl, pr};
}

ffi::Error check4(ffi::AnyBuffer::Dimensions d, const char* what) {
  if (d.size() != 4) return ffi::Error::InvalidArgument(std::string(what) + " must be rank 4");
  return ffi::Error::Success();
}

std::mutex exec_mu;
bool serial = true;

template <typename F>
ffi::Error guarded(F&& f) {
  try {
    if (serial) {
      std::lock_guard<std::mutex> lock(exec_mu);
      f();
    } else {
      f();
    }
  } catch (const dnnl::error& e) {
    return ffi::Error::Internal(std::string("oneDNN: ") + e.what());
  } catch (const std::exception& e) {
    return ffi::Error::Internal(e.what());
  }
  return ffi::Error::Success();
}

// y = conv(x, w): x (n, h, w, ci), w (kh, kw, ci, co), y (n, ho, wo, co).
ffi::Error ConvFwd(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> w, ffi::ResultBuffer<ffi::F32> y,
                   int64_t pt, int64_t pb, int64_t pl, int64_t pr) {
  if (auto e = check4(x.dimensions(), "x"); e.failure()) return e;
  auto wd = w.dimensions();
  Key k = make_key(x.dimensions(), wd[3], wd[0], wd[1], pt, pb, pl, pr);
  return guarded([&] {
    auto p = cached<Fwd>(k);
    Geometry g(k);
    thread_local std::vector<char> sbuf, wbuf;
    dnnl::stream s(engine());
    memory src(p->pd.src_desc(), engine(), x.typed_data());
    memory dst(p->pd.dst_desc(), engine(), y->typed_data());
    memory wu(memory::desc(g.wei, dt::f32, tag::hwio), engine(), w.typed_data());
    memory wei = wu;
    if (p->reorder) {
      wbuf.resize(p->pd.weights_desc().get_size());
      wei = memory(p->pd.weights_desc(), engine(), wbuf.data());
      p->wei_reorder.execute(s, wu, wei);
    }
    p->prim.execute(s, {{DNNL_ARG_SRC, src}, {DNNL_ARG_WEIGHTS, wei}, {DNNL_ARG_DST, dst},
                        {DNNL_ARG_SCRATCHPAD, scratch_for(p->pd, sbuf)}});
    s.wait();
  });
}

// dx = d conv / dx applied to g: g (n, ho, wo, co), w (kh, kw, ci, co), dx (n, h, w, ci).
ffi::Error ConvBwdData(ffi::Buffer<ffi::F32> g_, ffi::Buffer<ffi::F32> w,
                       ffi::ResultBuffer<ffi::F32> dx, int64_t pt, int64_t pb, int64_t pl,
                       int64_t pr) {
  auto wd = w.dimensions();
  Key k = make_key(dx->dimensions(), wd[3], wd[0], wd[1], pt, pb, pl, pr);
  return guarded([&] {
    auto p = cached<BwdData>(k);
    Geometry g(k);
    thread_local std::vector<char> sbuf, wbuf;
    dnnl::stream s(engine());
    memory ddst(p->pd.diff_dst_desc(), engine(), g_.typed_data());
    memory dsrc(p->pd.diff_src_desc(), engine(), dx->typed_data());
    memory wu(memory::desc(g.wei, dt::f32, tag::hwio), engine(), w.typed_data());
    memory wei = wu;
    if (p->reorder) {
      wbuf.resize(p->pd.weights_desc().get_size());
      wei = memory(p->pd.weights_desc(), engine(), wbuf.data());
      p->wei_reorder.execute(s, wu, wei);
    }
    p->prim.execute(s, {{DNNL_ARG_DIFF_DST, ddst}, {DNNL_ARG_WEIGHTS, wei},
                        {DNNL_ARG_DIFF_SRC, dsrc}, {DNNL_ARG_SCRATCHPAD, scratch_for(p->pd, sbuf)}});
    s.wait();
  });
}

// dw: x (n, h, w, ci), g (n, ho, wo, co), dw (kh, kw, ci, co).
ffi::Error ConvBwdWeights(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> g_,
                          ffi::ResultBuffer<ffi::F32> dw, int64_t pt, int64_t pb, int64_t pl,
                          int64_t pr) {
  auto wd = dw->dimensions();
  Key k = make_key(x.dimensions(), wd[3], wd[0], wd[1], pt, pb, pl, pr);
  return guarded([&] {
    auto p = cached<BwdWeights>(k);
    Geometry g(k);
    thread_local std::vector<char> sbuf, wbuf;
    dnnl::stream s(engine());
    memory src(p->pd.src_desc(), engine(), x.typed_data());
    memory ddst(p->pd.diff_dst_desc(), engine(), g_.typed_data());
    memory wu(memory::desc(g.wei, dt::f32, tag::hwio), engine(), dw->typed_data());
    memory dwei = wu;
    if (p->reorder) {
      wbuf.resize(p->pd.diff_weights_desc().get_size());
      dwei = memory(p->pd.diff_weights_desc(), engine(), wbuf.data());
    }
    p->prim.execute(s, {{DNNL_ARG_SRC, src}, {DNNL_ARG_DIFF_DST, ddst},
                        {DNNL_ARG_DIFF_WEIGHTS, dwei}, {DNNL_ARG_SCRATCHPAD, scratch_for(p->pd, sbuf)}});
    if (p->reorder) p->wei_reorder.execute(s, dwei, wu);
    s.wait();
  });
}

}  // namespace

#define PADS .Attr<int64_t>("pt").Attr<int64_t>("pb").Attr<int64_t>("pl").Attr<int64_t>("pr")

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpanocalConvFwd, ConvFwd,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>() PADS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(JpanocalConvBwdData, ConvBwdData,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>() PADS);
XLA_FFI_DEFINE_HANDLER_SYMBOL(JpanocalConvBwdWeights, ConvBwdWeights,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>() PADS);

extern "C" {
// 1: one oneDNN execution at a time (the default); 0: let XLA threads run them concurrently.
void JpanocalSetSerial(int on) { serial = on != 0; }
}
