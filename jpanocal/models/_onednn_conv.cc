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
#include <stdexcept>
#include <string>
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

// A 64-byte aligned view of at least `size` bytes of `buf` (grown as needed, kept per thread).
void* aligned(std::vector<char>& buf, size_t size) {
  buf.resize(size + 64);
  auto p = reinterpret_cast<std::uintptr_t>(buf.data());
  return reinterpret_cast<void*>((p + 63) & ~std::uintptr_t(63));
}

// The kernel in XLA's HWIO layout and in the layout the primitive chose, with the reorder
// between them (none when the two coincide).
struct Weights {
  memory::desc user, prim;
  dnnl::reorder reorder;
  bool differs = false;
  Weights() = default;
  Weights(const memory::dims& dims, const memory::desc& prim_desc, bool to_user)
      : user(dims, dt::f32, tag::hwio), prim(prim_desc), differs(user != prim_desc) {
    if (!differs) return;
    reorder = to_user ? dnnl::reorder(dnnl::reorder::primitive_desc(engine(), prim, engine(), user))
                      : dnnl::reorder(dnnl::reorder::primitive_desc(engine(), user, engine(), prim));
  }
  // HWIO `data` as the primitive's input (reordered into `buf` if needed).
  memory input(dnnl::stream& s, void* data, std::vector<char>& buf) const {
    memory u(user, engine(), data);
    if (!differs) return u;
    memory m(prim, engine(), aligned(buf, prim.get_size()));
    reorder.execute(s, u, m);
    return m;
  }
  // Where the primitive writes a kernel gradient; finish() moves it to HWIO `data`.
  memory output(void* data, std::vector<char>& buf) const {
    return differs ? memory(prim, engine(), aligned(buf, prim.get_size()))
                   : memory(user, engine(), data);
  }
  void finish(dnnl::stream& s, memory& m, void* data) const {
    if (!differs) return;
    memory u(user, engine(), data);
    reorder.execute(s, m, u);
  }
};

struct Fwd {
  dnnl::convolution_forward::primitive_desc pd;
  dnnl::convolution_forward prim;
  Weights wei;
  explicit Fwd(const Key& k) {
    Geometry g(k);
    pd = fwd_pd(g);
    prim = dnnl::convolution_forward(pd);
    wei = Weights(g.wei, pd.weights_desc(), false);
  }
};

struct BwdData {
  dnnl::convolution_backward_data::primitive_desc pd;
  dnnl::convolution_backward_data prim;
  Weights wei;
  explicit BwdData(const Key& k) {
    Geometry g(k);
    auto hint = fwd_pd(g);
    pd = dnnl::convolution_backward_data::primitive_desc(
        engine(), dnnl::algorithm::convolution_direct, memory::desc(g.src, dt::f32, tag::nhwc),
        memory::desc(g.wei, dt::f32, tag::any), memory::desc(g.dst, dt::f32, tag::nhwc),
        g.strides, g.pad_l, g.pad_r, hint, user_scratchpad());
    prim = dnnl::convolution_backward_data(pd);
    wei = Weights(g.wei, pd.weights_desc(), false);
  }
};

struct BwdWeights {
  dnnl::convolution_backward_weights::primitive_desc pd;
  dnnl::convolution_backward_weights prim;
  Weights wei;  // the primitive's diff-weights layout -> HWIO
  explicit BwdWeights(const Key& k) {
    Geometry g(k);
    auto hint = fwd_pd(g);
    pd = dnnl::convolution_backward_weights::primitive_desc(
        engine(), dnnl::algorithm::convolution_direct, memory::desc(g.src, dt::f32, tag::nhwc),
        memory::desc(g.wei, dt::f32, tag::any), memory::desc(g.dst, dt::f32, tag::nhwc),
        g.strides, g.pad_l, g.pad_r, hint, user_scratchpad());
    prim = dnnl::convolution_backward_weights(pd);
    wei = Weights(g.wei, pd.diff_weights_desc(), true);
  }
};

// One primitive per shape, created on first use (one cache and lock per primitive kind).
template <typename T, typename K>
std::shared_ptr<T> cached(const K& k) {
  static std::mutex mu;
  static std::map<K, std::shared_ptr<T>> cache;
  std::lock_guard<std::mutex> lock(mu);
  auto it = cache.find(k);
  if (it != cache.end()) return it->second;
  auto p = std::make_shared<T>(k);
  cache.emplace(k, p);
  return p;
}

memory scratch_for(const dnnl::primitive_desc_base& pd, std::vector<char>& buf) {
  auto d = pd.scratchpad_desc();
  return memory(d, engine(), aligned(buf, d.get_size()));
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
  if (auto e = check4(w.dimensions(), "w"); e.failure()) return e;
  auto wd = w.dimensions();
  Key k = make_key(x.dimensions(), wd[3], wd[0], wd[1], pt, pb, pl, pr);
  return guarded([&] {
    auto p = cached<Fwd>(k);
    thread_local std::vector<char> sbuf, wbuf;
    dnnl::stream s(engine());
    memory src(p->pd.src_desc(), engine(), x.typed_data());
    memory dst(p->pd.dst_desc(), engine(), y->typed_data());
    memory wei = p->wei.input(s, w.typed_data(), wbuf);
    p->prim.execute(s, {{DNNL_ARG_SRC, src}, {DNNL_ARG_WEIGHTS, wei}, {DNNL_ARG_DST, dst},
                        {DNNL_ARG_SCRATCHPAD, scratch_for(p->pd, sbuf)}});
    s.wait();
  });
}

// dx = d conv / dx applied to g: g (n, ho, wo, co), w (kh, kw, ci, co), dx (n, h, w, ci).
ffi::Error ConvBwdData(ffi::Buffer<ffi::F32> g_, ffi::Buffer<ffi::F32> w,
                       ffi::ResultBuffer<ffi::F32> dx, int64_t pt, int64_t pb, int64_t pl,
                       int64_t pr) {
  if (auto e = check4(dx->dimensions(), "dx"); e.failure()) return e;
  if (auto e = check4(w.dimensions(), "w"); e.failure()) return e;
  auto wd = w.dimensions();
  Key k = make_key(dx->dimensions(), wd[3], wd[0], wd[1], pt, pb, pl, pr);
  return guarded([&] {
    auto p = cached<BwdData>(k);
    thread_local std::vector<char> sbuf, wbuf;
    dnnl::stream s(engine());
    memory ddst(p->pd.diff_dst_desc(), engine(), g_.typed_data());
    memory dsrc(p->pd.diff_src_desc(), engine(), dx->typed_data());
    memory wei = p->wei.input(s, w.typed_data(), wbuf);
    p->prim.execute(s, {{DNNL_ARG_DIFF_DST, ddst}, {DNNL_ARG_WEIGHTS, wei},
                        {DNNL_ARG_DIFF_SRC, dsrc}, {DNNL_ARG_SCRATCHPAD, scratch_for(p->pd, sbuf)}});
    s.wait();
  });
}

// dw: x (n, h, w, ci), g (n, ho, wo, co), dw (kh, kw, ci, co).
ffi::Error ConvBwdWeights(ffi::Buffer<ffi::F32> x, ffi::Buffer<ffi::F32> g_,
                          ffi::ResultBuffer<ffi::F32> dw, int64_t pt, int64_t pb, int64_t pl,
                          int64_t pr) {
  if (auto e = check4(x.dimensions(), "x"); e.failure()) return e;
  if (auto e = check4(dw->dimensions(), "dw"); e.failure()) return e;
  auto wd = dw->dimensions();
  Key k = make_key(x.dimensions(), wd[3], wd[0], wd[1], pt, pb, pl, pr);
  return guarded([&] {
    auto p = cached<BwdWeights>(k);
    thread_local std::vector<char> sbuf, wbuf;
    dnnl::stream s(engine());
    memory src(p->pd.src_desc(), engine(), x.typed_data());
    memory ddst(p->pd.diff_dst_desc(), engine(), g_.typed_data());
    memory dwei = p->wei.output(dw->typed_data(), wbuf);
    p->prim.execute(s, {{DNNL_ARG_SRC, src}, {DNNL_ARG_DIFF_DST, ddst},
                        {DNNL_ARG_DIFF_WEIGHTS, dwei}, {DNNL_ARG_SCRATCHPAD, scratch_for(p->pd, sbuf)}});
    p->wei.finish(s, dwei, dw->typed_data());
    s.wait();
  });
}

// ---------------------------------------------------------------------------------------
// Dense 3×3 max-pool, stride 1, padding 1 (padded cells never win: torch MaxPool2d(3, 1, 1)),
// NHWC float32. The forward writes oneDNN's workspace (which window cell won, first maximum
// in row-major window order, the tie rule of torch and XLA); the backward routes each
// output's gradient to that cell.

using PoolKey = std::array<int64_t, 4>;  // n, h, w, c

struct PoolFwd {
  dnnl::pooling_forward::primitive_desc pd;
  dnnl::pooling_forward prim;
  explicit PoolFwd(const PoolKey& k) {
    memory::desc md({k[0], k[3], k[1], k[2]}, dt::f32, tag::nhwc);
    pd = dnnl::pooling_forward::primitive_desc(
        engine(), dnnl::prop_kind::forward_training, dnnl::algorithm::pooling_max, md, md,
        {1, 1}, {3, 3}, {0, 0}, {1, 1}, {1, 1}, user_scratchpad());
    prim = dnnl::pooling_forward(pd);
  }
};

struct PoolBwd {
  dnnl::pooling_backward::primitive_desc pd;
  dnnl::pooling_backward prim;
  explicit PoolBwd(const PoolKey& k) {
    memory::desc md({k[0], k[3], k[1], k[2]}, dt::f32, tag::nhwc);
    auto hint = cached<PoolFwd>(k)->pd;
    pd = dnnl::pooling_backward::primitive_desc(engine(), dnnl::algorithm::pooling_max, md, md,
                                                {1, 1}, {3, 3}, {0, 0}, {1, 1}, {1, 1}, hint,
                                                user_scratchpad());
    prim = dnnl::pooling_backward(pd);
  }
};

PoolKey pool_key(ffi::AnyBuffer::Dimensions d) { return PoolKey{d[0], d[1], d[2], d[3]}; }

// y = maxpool(x), ws = the workspace (bytes, size from JpanocalPoolWorkspaceBytes).
ffi::Error PoolFwdImpl(ffi::Buffer<ffi::F32> x, ffi::ResultBuffer<ffi::F32> y,
                       ffi::ResultBuffer<ffi::U8> ws) {
  if (auto e = check4(x.dimensions(), "x"); e.failure()) return e;
  PoolKey k = pool_key(x.dimensions());
  return guarded([&] {
    auto p = cached<PoolFwd>(k);
    if (ws->element_count() < p->pd.workspace_desc().get_size())
      throw std::runtime_error("max-pool workspace buffer too small");
    thread_local std::vector<char> sbuf;
    dnnl::stream s(engine());
    memory src(p->pd.src_desc(), engine(), x.typed_data());
    memory dst(p->pd.dst_desc(), engine(), y->typed_data());
    memory wsm(p->pd.workspace_desc(), engine(), ws->typed_data());
    p->prim.execute(s, {{DNNL_ARG_SRC, src}, {DNNL_ARG_DST, dst}, {DNNL_ARG_WORKSPACE, wsm},
                        {DNNL_ARG_SCRATCHPAD, scratch_for(p->pd, sbuf)}});
    s.wait();
  });
}

// dx = the max-pool's VJP applied to g, from the forward's workspace.
ffi::Error PoolBwdImpl(ffi::Buffer<ffi::F32> g_, ffi::Buffer<ffi::U8> ws,
                       ffi::ResultBuffer<ffi::F32> dx) {
  if (auto e = check4(dx->dimensions(), "dx"); e.failure()) return e;
  PoolKey k = pool_key(dx->dimensions());
  return guarded([&] {
    auto p = cached<PoolBwd>(k);
    thread_local std::vector<char> sbuf;
    dnnl::stream s(engine());
    memory ddst(p->pd.diff_dst_desc(), engine(), g_.typed_data());
    memory dsrc(p->pd.diff_src_desc(), engine(), dx->typed_data());
    memory wsm(p->pd.workspace_desc(), engine(), ws.typed_data());
    p->prim.execute(s, {{DNNL_ARG_DIFF_DST, ddst}, {DNNL_ARG_WORKSPACE, wsm},
                        {DNNL_ARG_DIFF_SRC, dsrc}, {DNNL_ARG_SCRATCHPAD, scratch_for(p->pd, sbuf)}});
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

XLA_FFI_DEFINE_HANDLER_SYMBOL(JpanocalPoolFwd, PoolFwdImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::F32>>()
                                  .Ret<ffi::Buffer<ffi::U8>>());
XLA_FFI_DEFINE_HANDLER_SYMBOL(JpanocalPoolBwd, PoolBwdImpl,
                              ffi::Ffi::Bind()
                                  .Arg<ffi::Buffer<ffi::F32>>()
                                  .Arg<ffi::Buffer<ffi::U8>>()
                                  .Ret<ffi::Buffer<ffi::F32>>());

extern "C" {
// Bytes of the max-pool workspace for an (n, h, w, c) input; -1 if oneDNN refuses the shape.
int64_t JpanocalPoolWorkspaceBytes(int64_t n, int64_t h, int64_t w, int64_t c) {
  try {
    return static_cast<int64_t>(cached<PoolFwd>(PoolKey{n, h, w, c})->pd.workspace_desc().get_size());
  } catch (const std::exception&) {
    return -1;
  }
}

// 1: one oneDNN execution at a time (the default); 0: let XLA threads run them concurrently.
void JpanocalSetSerial(int on) { serial = on != 0; }
}
