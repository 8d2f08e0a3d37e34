// The uniform of the pooling family's window shaders (pool.wgsl, pool_backward.wgsl; Rust twin:
// backend::gpu::pool::PoolParams): `planes` planes of h x w, a kernel x kernel window at `stride`
// with `pad`, an ho x wo output. Also the family's workgroup size, WG (one invocation a element).

struct Params {
    planes: u32,
    h: u32,
    w: u32,
    kernel: u32,
    stride: u32,
    pad: u32,
    ho: u32,
    wo: u32,
}

const WG: u32 = WG_1D;

// The window range one invocation walks: `base`, the offset of its plane in the array it reads;
// `ys` and `xs`, [start, end) of rows and columns there; `at`, its own in-plane index.
struct Window {
    base: u32,
    ys: vec2<u32>,
    xs: vec2<u32>,
    at: u32,
}
