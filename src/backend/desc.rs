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
