//! Backend-neutral kernel descriptors and op enums: what an op hands to either backend. The CPU
//! and GPU backends both import from here and never from each other.

/// Defines a field-less `#[repr(u32)]` op enum whose discriminants are its op codes, with a
/// `WGSL` table of `(constant name, code)` that the shader prelude turns into WGSL constants, so
/// the codes are numbered once (by declaration order).
macro_rules! op_codes {
    ($(#[$m:meta])* pub enum $name:ident : $prefix:literal { $($(#[$vm:meta])* $v:ident = $w:literal),* $(,)? }) => {
        $(#[$m])*
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        #[repr(u32)]
        pub enum $name { $($(#[$vm])* $v),* }
        impl $name {
            /// `(WGSL constant name, op code)` of every variant, for the generated shader prelude.
            pub const WGSL: &'static [(&'static str, u32)] = &[$((concat!($prefix, $w), $name::$v as u32)),*];
        }
    };
}

op_codes! {
    /// A unary map's op code (`Unary` without its scalar arguments).
    pub enum UnaryOp: "UNARY_" {
        /// -x
        Neg = "NEG",
        /// max(x, 0)
        Relu = "RELU",
        /// GELU, erf form
        GeluErf = "GELU_ERF",
        /// GELU, tanh form
        GeluTanh = "GELU_TANH",
        /// x sigmoid(x)
        Silu = "SILU",
        /// x tanh(softplus(x))
        Mish = "MISH",
        /// e^x
        Exp = "EXP",
        /// ln x
        Log = "LOG",
        /// sqrt x
        Sqrt = "SQRT",
        /// 1 / sqrt x
        Rsqrt = "RSQRT",
        /// tanh x
        Tanh = "TANH",
        /// 1 / (1 + e^-x)
        Sigmoid = "SIGMOID",
        /// |x|
        Abs = "ABS",
        /// x^2
        Square = "SQUARE",
        /// 1 / x
        Recip = "RECIP",
        /// sin x
        Sin = "SIN",
        /// cos x
        Cos = "COS",
        /// x + a
        AddScalar = "ADD_SCALAR",
        /// x * a
        MulScalar = "MUL_SCALAR",
        /// x^a
        PowScalar = "POW_SCALAR",
        /// min(max(x, lo), hi)
        Clamp = "CLAMP",
        /// ln(1 + e^x)
        Softplus = "SOFTPLUS",
    }
}

op_codes! {
    /// A binary op; the discriminant is the GPU op code.
    pub enum Binary: "BINARY_" {
        /// a + b
        Add = "ADD",
        /// a - b
        Sub = "SUB",
        /// a * b
        Mul = "MUL",
        /// a / b
        Div = "DIV",
        /// max(a, b)
        Maximum = "MAXIMUM",
        /// min(a, b)
        Minimum = "MINIMUM",
    }
}

op_codes! {
    /// Which operand of a binary op a gradient is for.
    pub enum Side: "SIDE_" {
        /// The left operand `a`.
        Lhs = "LHS",
        /// The right operand `b`.
        Rhs = "RHS",
    }
}

/// A unary map; [`UnaryOp`] is its op code without the scalar arguments.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Unary {
    /// -x
    Neg,
    /// max(x, 0)
    Relu,
    /// 0.5 x (1 + erf(x / sqrt 2)), erf by Abramowitz & Stegun 7.1.26 (|error| <= 1.5e-7).
    GeluErf,
    /// 0.5 x (1 + tanh(sqrt(2/pi) (x + 0.044715 x^3)))
    GeluTanh,
    /// x sigmoid(x)
    Silu,
    /// x tanh(softplus(x))
    Mish,
    /// e^x
    Exp,
    /// ln x
    Log,
    /// sqrt x
    Sqrt,
    /// 1 / sqrt x
    Rsqrt,
    /// tanh x
    Tanh,
    /// 1 / (1 + e^-x)
    Sigmoid,
    /// |x|
    Abs,
    /// x^2
    Square,
    /// 1 / x
    Recip,
    /// sin x
    Sin,
    /// cos x
    Cos,
    /// x + a
    AddScalar(f32),
    /// x * a
    MulScalar(f32),
    /// x^a
    PowScalar(f32),
    /// min(max(x, lo), hi)
    Clamp(f32, f32),
    /// ln(1 + e^x), computed stably
    Softplus,
}

impl Unary {
    /// The op code and scalar arguments the shader takes.
    pub fn code(self) -> (u32, f32, f32) {
        use Unary::*;
        let (a, b) = match self {
            AddScalar(a) | MulScalar(a) | PowScalar(a) => (a, 0.0),
            Clamp(lo, hi) => (lo, hi),
            _ => (0.0, 0.0),
        };
        (self.op() as u32, a, b)
    }

    /// The op without its scalar arguments.
    pub fn op(self) -> UnaryOp {
        use Unary::*;
        match self {
            Neg => UnaryOp::Neg,
            Relu => UnaryOp::Relu,
            GeluErf => UnaryOp::GeluErf,
            GeluTanh => UnaryOp::GeluTanh,
            Silu => UnaryOp::Silu,
            Mish => UnaryOp::Mish,
            Exp => UnaryOp::Exp,
            Log => UnaryOp::Log,
            Sqrt => UnaryOp::Sqrt,
            Rsqrt => UnaryOp::Rsqrt,
            Tanh => UnaryOp::Tanh,
            Sigmoid => UnaryOp::Sigmoid,
            Abs => UnaryOp::Abs,
            Square => UnaryOp::Square,
            Recip => UnaryOp::Recip,
            Sin => UnaryOp::Sin,
            Cos => UnaryOp::Cos,
            AddScalar(_) => UnaryOp::AddScalar,
            MulScalar(_) => UnaryOp::MulScalar,
            PowScalar(_) => UnaryOp::PowScalar,
            Clamp(..) => UnaryOp::Clamp,
            Softplus => UnaryOp::Softplus,
        }
    }
}

impl Unary {
    /// The op's name (autodiff node names, error messages).
    pub fn name(self) -> &'static str {
        use Unary::*;
        match self {
            Neg => "neg",
            Relu => "relu",
            GeluErf => "gelu",
            GeluTanh => "gelu_tanh",
            Silu => "silu",
            Mish => "mish",
            Exp => "exp",
            Log => "log",
            Sqrt => "sqrt",
            Rsqrt => "rsqrt",
            Tanh => "tanh",
            Sigmoid => "sigmoid",
            Abs => "abs",
            Square => "square",
            Recip => "recip",
            Sin => "sin",
            Cos => "cos",
            AddScalar(_) => "add_scalar",
            MulScalar(_) => "mul_scalar",
            PowScalar(_) => "pow_scalar",
            Clamp(..) => "clamp",
            Softplus => "softplus",
        }
    }
}

impl Binary {
    /// The op's name (autodiff node names, error messages).
    pub fn name(self) -> &'static str {
        match self {
            Binary::Add => "add",
            Binary::Sub => "sub",
            Binary::Mul => "mul",
            Binary::Div => "div",
            Binary::Maximum => "maximum",
            Binary::Minimum => "minimum",
        }
    }
}

/// The axes of a `sum_to` reduction: (extent, stride in the source) of the kept axes, row-major in
/// the target's layout, and of the summed axes.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct SumToPlan {
    /// Kept axes (target extent == source extent > 1), outermost first.
    pub kept: Vec<(usize, usize)>,
    /// Summed axes (target extent 1 or absent, source extent > 1), outermost first.
    pub summed: Vec<(usize, usize)>,
}

impl SumToPlan {
    /// The plan for summing a contiguous `src` shape down to `target` (right-aligned, numpy rules);
    /// `None` when `target` does not broadcast to `src`.
    pub fn new(src: &[usize], target: &[usize]) -> Option<SumToPlan> {
        if target.len() > src.len() {
            // Extra leading target axes must be 1.
            let extra = target.len() - src.len();
            if target[..extra].iter().any(|&d| d != 1) {
                return None;
            }
            return SumToPlan::new(src, &target[extra..]);
        }
        let st = crate::tensor::strides(src);
        let off = src.len() - target.len();
        let mut plan = SumToPlan::default();
        for (d, (&e, &s)) in src.iter().zip(&st).enumerate() {
            let t = if d < off { 1 } else { target[d - off] };
            if e == 1 {
                if t != 1 {
                    return None;
                }
                continue;
            }
            if t == e {
                plan.kept.push((e, s));
            } else if t == 1 {
                plan.summed.push((e, s));
            } else {
                return None;
            }
        }
        Some(plan)
    }

    /// Number of output elements.
    pub fn n_out(&self) -> usize {
        self.kept.iter().map(|a| a.0).product()
    }

    /// Number of source elements summed into each output element.
    pub fn n_sum(&self) -> usize {
        self.summed.iter().map(|a| a.0).product()
    }
}

/// One batched product: `batch` times C[M,N] = op(A)[M,K] op(B)[K,N] (+ bias[N] on every row).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Gemm {
    /// Number of products (1 for a plain 2-D matmul).
    pub batch: usize,
    /// Rows of the output.
    pub m: usize,
    /// The contracted dimension.
    pub k: usize,
    /// Columns of the output.
    pub n: usize,
    /// A is stored as [K, M] per batch item instead of [M, K].
    pub trans_a: bool,
    /// B is stored as [N, K] per batch item instead of [K, N].
    pub trans_b: bool,
    /// B has one matrix per batch item; false means one 2-D B shared by all items.
    pub b_batched: bool,
}

impl Gemm {
    /// Row and column strides of A's logical [M, K] view.
    pub fn a_strides(&self) -> (usize, usize) {
        if self.trans_a { (1, self.m) } else { (self.k, 1) }
    }
    /// Row and column strides of B's logical [K, N] view.
    pub fn b_strides(&self) -> (usize, usize) {
        if self.trans_b { (1, self.k) } else { (self.n, 1) }
    }
    /// Elements between consecutive B matrices (0 when B is broadcast).
    pub fn b_batch_stride(&self) -> usize {
        if self.b_batched { self.k * self.n } else { 0 }
    }
    /// The same product with a broadcast B and untransposed A folded into one [batch*M, K] GEMM:
    /// identical memory, one large call instead of many small ones.
    pub fn folded(&self) -> Gemm {
        if self.batch > 1 && !self.b_batched && !self.trans_a {
            Gemm { batch: 1, m: self.batch * self.m, ..*self }
        } else {
            *self
        }
    }
}

/// Sizes of one attention call: `bh` = batch * heads independent problems.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AttnShape {
    /// Batch times heads.
    pub bh: usize,
    /// Query length.
    pub l: usize,
    /// Key / value length.
    pub s: usize,
    /// Head dimension.
    pub d: usize,
}

/// The sizes of one convolution, checked by `ops::conv2d` before any kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Conv2dGeom {
    /// Batch.
    pub b: usize,
    /// Input channels.
    pub c: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Output channels.
    pub o: usize,
    /// Kernel height.
    pub kh: usize,
    /// Kernel width.
    pub kw: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Zero padding (both sides of both axes).
    pub padding: usize,
    /// Output height, `(h + 2 padding - kh) / stride + 1`.
    pub ho: usize,
    /// Output width, `(w + 2 padding - kw) / stride + 1`.
    pub wo: usize,
}

impl Conv2dGeom {
    /// The geometry, or `None` when the kernel is larger than the padded input or stride is 0.
    pub fn new(x: [usize; 4], weight: [usize; 4], stride: usize, padding: usize) -> Option<Conv2dGeom> {
        let [b, c, h, w] = x;
        let [o, _, kh, kw] = weight;
        if stride == 0 || kh == 0 || kw == 0 || h + 2 * padding < kh || w + 2 * padding < kw {
            return None;
        }
        let ho = (h + 2 * padding - kh) / stride + 1;
        let wo = (w + 2 * padding - kw) / stride + 1;
        Some(Conv2dGeom { b, c, h, w, o, kh, kw, stride, padding, ho, wo })
    }
    /// Output pixels per image.
    pub fn pixels(&self) -> usize {
        self.ho * self.wo
    }
    /// The GEMM depth, `c * kh * kw`.
    pub fn depth(&self) -> usize {
        self.c * self.kh * self.kw
    }
}

/// The sizes of one pooling, checked by `ops::pool` before any kernel runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PoolGeom {
    /// Planes (batch x channels).
    pub planes: usize,
    /// Input height.
    pub h: usize,
    /// Input width.
    pub w: usize,
    /// Square window side.
    pub kernel: usize,
    /// Stride (both axes).
    pub stride: usize,
    /// Padding (both sides of both axes).
    pub padding: usize,
    /// Output height, `(h + 2 padding - kernel) / stride + 1`.
    pub ho: usize,
    /// Output width.
    pub wo: usize,
}

/// Hyper-parameters of one AdamW step (PyTorch's `torch.optim.AdamW` semantics).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AdamWStep {
    /// Learning rate.
    pub lr: f32,
    /// First-moment decay.
    pub beta1: f32,
    /// Second-moment decay.
    pub beta2: f32,
    /// Added to sqrt(v_hat) in the denominator.
    pub eps: f32,
    /// Decoupled weight decay: p *= 1 - lr * weight_decay before the Adam update.
    pub weight_decay: f32,
    /// 1 - beta1^t (t = 1 on the first step).
    pub bias_correction1: f32,
    /// sqrt(1 - beta2^t).
    pub bias_correction2_sqrt: f32,
}

impl AdamWStep {
    /// The step for iteration `t` (1-based), bias corrections computed in f64.
    pub fn new(lr: f32, beta1: f32, beta2: f32, eps: f32, weight_decay: f32, t: u64) -> AdamWStep {
        let t = t.max(1) as i32;
        AdamWStep {
            lr,
            beta1,
            beta2,
            eps,
            weight_decay,
            bias_correction1: (1.0 - (beta1 as f64).powi(t)) as f32,
            bias_correction2_sqrt: (1.0 - (beta2 as f64).powi(t)).sqrt() as f32,
        }
    }
}
