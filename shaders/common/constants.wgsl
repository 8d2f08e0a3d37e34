// Constants every family may use, joined in front of every shader after the constants generated
// from Rust (src/backend/gpu/prelude.rs).

// Below every real score; stands for -inf (WGSL has no infinity literal).
const NEG_BIG: f32 = -3.0e38;
// The largest finite f32 (stands for +inf in distance minima).
const FLT_MAX: f32 = 3.40282347e+38;
