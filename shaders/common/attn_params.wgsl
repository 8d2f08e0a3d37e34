// The uniform of the attention family (attention.wgsl, attention_backward.wgsl; Rust twin:
// backend::gpu::attention::AttnParams): per (batch, head) L query rows and S keys of head dim d,
// the score scale 1/sqrt(d), whether a [L, S] mask is bound, and the first (batch, head) of this
// dispatch (more than 65535 take several).

struct Params {
    l: u32,
    s: u32,
    d: u32,
    has_mask: u32,
    scale: f32,
    bh0: u32,
}

