// The uniform of the layer-norm family's shaders (layer_norm.wgsl, layer_norm_backward.wgsl; Rust
// twin: backend::gpu::layer_norm::NormParams): `rows` rows of length `d`, and the flags (bit 0 =
// weight given, bit 1 = bias given, bit 2 = RMS norm). Also the family's workgroup size, WG_ROW.

struct Params {
    rows: u32,
    d: u32,
    eps: f32,
    flags: u32,
}

const WG: u32 = WG_ROW;
