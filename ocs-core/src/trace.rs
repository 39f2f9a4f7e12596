//! Trace once, then differentiate the graph: Jacobians of macro-made models at hand-written speed.
//!
//! [`ad::jacobian`](crate::ad::jacobian) re-runs the user's function once per chunk of dual
//! directions and carries every chunk's derivative parts through every operation, even where
//! an operation depends on none of those directions. Here the function is instead run with
//! the recording scalar [`Traced`]:
//!
//! 1. **Record** (once per structure, allocates): every operation on a traced value becomes a
//!    node of a tape; operations on constants only are folded on the spot (they never reach
//!    the tape), nodes no output depends on are dropped, and each node learns which chunks of
//!    [`LANES`] variables it depends on. Per chunk, a straight-line program lists only the
//!    nodes that depend on that chunk.
//! 2. **Capture** (every call, no allocation): the function runs again with [`Traced`]
//!    values that carry a structural hash instead of a node index. This costs about one `f64`
//!    evaluation, yields the outputs' values, and collects every constant that meets a traced
//!    value (so constants that depend on `t`, the mode or the model's parameters are always
//!    current). The outputs' hashes identify the tape to use: a function whose operations
//!    differ (it branched on a traced value, or on `t`) gets a different key, is recorded
//!    again as a separate variant, and after [`MAX_VARIANTS`] variants falls back to dual
//!    numbers.
//! 3. **Differentiate** (every call, no allocation): one value pass over the tape computes
//!    each node's local partial derivatives, with num-dual's [`Dual64`] for every operation
//!    beyond `+ − × ÷` (so the local derivatives are num-dual's, by construction); then per
//!    chunk a forward pass propagates `LANES` derivative parts, as fixed arrays, through the
//!    nodes that depend on that chunk only.
//!
//! The derivatives are those of forward-mode dual numbers over the same operations (the
//! chain rule applied to the same local derivatives, in a different order), so they agree with
//! [`ad::jacobian`](crate::ad::jacobian) to rounding. Tapes are immutable after recording and
//! shared by all threads ([`TapeCache`]); the scratch of the passes is per thread and grows
//! once, so calls on a recorded structure allocate nothing.
//!
//! num-dual stays the forward-mode engine: every local derivative beyond the four arithmetic
//! operations is num-dual's (`Dual64` evaluated at the node), the propagation is forward mode
//! (directional derivatives carried from the inputs to the outputs), and Hessians, small
//! models (≤ 8 variables, [`use_tape`](crate::ad::use_tape)) and every structure that cannot be
//! taped use num-dual's dual numbers directly.
//!
//! Semantics that differ from plain dual numbers: none in the derivatives. Comparisons and
//! [`Scalar::value`] see the value, as with dual numbers; `mul_add` is unfused, as num-dual's.
//! A multiplication by a constant 0 yields a structural zero (its value is still computed, so
//! a NaN or infinite factor still shows in the value, but its derivative is 0 rather than NaN).

use crate::ad::XuFunction;
use crate::problem::ConstraintValues;
use crate::Scalar;
use nalgebra::{ComplexField, RealField, SVector};
use num_dual::Dual64;
use std::cell::RefCell;
use std::collections::HashMap;
use std::fmt;
use std::hash::{BuildHasherDefault, DefaultHasher};
use std::ops::{
    Add, AddAssign, Div, DivAssign, Mul, MulAssign, Neg, Rem, RemAssign, Sub, SubAssign,
};
use std::sync::{Mutex, OnceLock};

/// Derivative directions per forward pass over a tape (one AVX-512 register of `f64`).
pub const LANES: usize = 8;

/// Structurally different tapes kept per function before it falls back to dual numbers.
pub const MAX_VARIANTS: usize = 32;

/// Tag of a constant that is on no tape.
const LIT: u64 = u64::MAX;
/// Bit set in the tags of captured values (structural hashes); clear in node indices.
const CAPTURED: u64 = 1 << 63;

/// The recording scalar: a value and where it came from (a tape node, a structural hash, or
/// nowhere: a constant). Users never see it; `#[ocs::system]` calls their functions with it.
#[derive(Clone, Copy, Debug)]
pub struct Traced {
    v: f64,
    tag: u64,
}

/// Operations a tape records.
#[derive(Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Debug)]
#[repr(u8)]
enum Op {
    Input,
    Const,
    Add,
    Sub,
    Mul,
    Div,
    Neg,
    Rem,
    Sin,
    Cos,
    Tan,
    Asin,
    Acos,
    Atan,
    Sinh,
    Cosh,
    Tanh,
    Asinh,
    Acosh,
    Atanh,
    Exp,
    Exp2,
    ExpM1,
    Ln,
    Ln1p,
    Log2,
    Log10,
    Sqrt,
    Cbrt,
    Abs,
    Floor,
    Ceil,
    Round,
    Trunc,
    Fract,
    Signum,
    Powi,
    Powf,
    Atan2,
    Hypot,
    Max,
    Min,
    Copysign,
}

/// The value of an operation (capture and constant folding).
#[inline(always)]
fn eval(op: Op, p: i32, a: f64, b: f64) -> f64 {
    match op {
        Op::Input | Op::Const => a,
        Op::Add => a + b,
        Op::Sub => a - b,
        Op::Mul => a * b,
        Op::Div => a / b,
        Op::Neg => -a,
        _ => eval_slow(op, p, a, b),
    }
}

#[inline(never)]
fn eval_slow(op: Op, p: i32, a: f64, b: f64) -> f64 {
    partials(op, p, a, b).0
}

/// Value and local partial derivatives `(v, ∂v/∂a, ∂v/∂b)`; beyond `+ − × ÷` by num-dual.
#[inline(always)]
fn partials(op: Op, p: i32, a: f64, b: f64) -> (f64, f64, f64) {
    match op {
        Op::Input | Op::Const => (a, 0.0, 0.0),
        Op::Add => (a + b, 1.0, 1.0),
        Op::Sub => (a - b, 1.0, -1.0),
        Op::Mul => (a * b, b, a),
        Op::Div => {
            let r = 1.0 / b;
            let v = a / b;
            (v, r, -v * r)
        }
        Op::Neg => (-a, -1.0, 0.0),
        _ => partials_dual(op, p, a, b),
    }
}

#[inline(never)]
fn partials_dual(op: Op, p: i32, a: f64, b: f64) -> (f64, f64, f64) {
    let da = Dual64::new(a, 1.0);
    let unary = |d: Dual64| (d.re, d.eps, 0.0);
    // Binary operations: one dual evaluation per argument.
    let binary = |f: fn(Dual64, Dual64) -> Dual64| {
        let x = f(Dual64::new(a, 1.0), Dual64::new(b, 0.0));
        let y = f(Dual64::new(a, 0.0), Dual64::new(b, 1.0));
        (x.re, x.eps, y.eps)
    };
    match op {
        Op::Rem => (a % b, 1.0, -(a / b).trunc()),
        Op::Sin => unary(da.sin()),
        Op::Cos => unary(da.cos()),
        Op::Tan => unary(da.tan()),
        Op::Asin => unary(da.asin()),
        Op::Acos => unary(da.acos()),
        Op::Atan => unary(da.atan()),
        Op::Sinh => unary(da.sinh()),
        Op::Cosh => unary(da.cosh()),
        Op::Tanh => unary(da.tanh()),
        Op::Asinh => unary(da.asinh()),
        Op::Acosh => unary(da.acosh()),
        Op::Atanh => unary(da.atanh()),
        Op::Exp => unary(da.exp()),
        Op::Exp2 => unary(da.exp2()),
        Op::ExpM1 => unary(da.exp_m1()),
        Op::Ln => unary(da.ln()),
        Op::Ln1p => unary(da.ln_1p()),
        Op::Log2 => unary(da.log2()),
        Op::Log10 => unary(da.log10()),
        Op::Sqrt => unary(da.sqrt()),
        Op::Cbrt => unary(da.cbrt()),
        Op::Abs => unary(ComplexField::abs(da)),
        Op::Floor => unary(da.floor()),
        Op::Ceil => unary(da.ceil()),
        Op::Round => unary(da.round()),
        Op::Trunc => unary(da.trunc()),
        Op::Fract => unary(da.fract()),
        Op::Signum => unary(ComplexField::signum(da)),
        Op::Powi => unary(da.powi(p)),
        Op::Powf => binary(|x, y| x.powf(y)),
        Op::Atan2 => binary(|x, y| x.atan2(y)),
        Op::Hypot => binary(|x, y| x.hypot(y)),
        Op::Max => binary(RealField::max),
        Op::Min => binary(RealField::min),
        Op::Copysign => binary(|x, y| x.copysign(y)),
        Op::Input | Op::Const | Op::Add | Op::Sub | Op::Mul | Op::Div | Op::Neg => {
            partials(op, p, a, b)
        }
    }
}

#[inline(always)]
fn mix(h: u64) -> u64 {
    let h = (h ^ (h >> 31)).wrapping_mul(0xD6E8_FEB8_6659_FD93);
    let h = (h ^ (h >> 29)).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    h ^ (h >> 32)
}

/// Structural hash of a node from its operation and its arguments' hashes (order matters).
/// One multiply: it runs on every operation of every capture.
#[inline(always)]
fn node_hash(op: Op, p: i32, ha: u64, hb: u64) -> u64 {
    let h = (ha.rotate_left(23) ^ hb ^ ((op as u64) << 32 | p as u32 as u64))
        .wrapping_mul(0x9E37_79B9_7F4A_7C15);
    (h ^ (h >> 29)) | CAPTURED
}

fn leaf_hash(op: Op, index: usize) -> u64 {
    node_hash(op, 0, index as u64, 0x27d4_eb2f)
}

#[derive(Clone, Copy, PartialEq, Eq)]
enum Phase {
    Idle,
    Record,
    Capture,
}

/// A node while recording.
#[derive(Clone, Copy)]
struct RNode {
    op: Op,
    p: i32,
    a: u32,
    b: u32,
    hash: u64,
}

/// Per-thread recording and capture state.
struct State {
    phase: Phase,
    nodes: Vec<RNode>,
    /// Constants in the order they met a traced value: recorded or captured.
    consts: Vec<f64>,
    /// Recording: the node of every `(op, p, a, b)` seen.
    seen: HashMap<(u8, i32, u32, u32), u32, BuildHasherDefault<DefaultHasher>>,
}

thread_local! {
    static STATE: RefCell<State> = const {
        RefCell::new(State { phase: Phase::Idle, nodes: Vec::new(), consts: Vec::new(), seen: HashMap::with_hasher(BuildHasherDefault::new()) })
    };
}

impl Traced {
    /// A constant (on no tape).
    #[inline(always)]
    pub const fn constant(v: f64) -> Self {
        Traced { v, tag: LIT }
    }

    /// The value.
    #[inline(always)]
    pub fn re(self) -> f64 {
        self.v
    }

    /// The tag of a constant that meets a traced value: a new tape node when recording,
    /// the next captured constant's hash when capturing.
    #[inline(never)]
    fn lift(v: f64) -> u64 {
        STATE.with(|s| {
            let mut s = s.borrow_mut();
            let k = s.consts.len();
            s.consts.push(v);
            let hash = leaf_hash(Op::Const, k);
            match s.phase {
                Phase::Record => {
                    let id = s.nodes.len() as u64;
                    s.nodes.push(RNode {
                        op: Op::Const,
                        p: k as i32,
                        a: 0,
                        b: 0,
                        hash,
                    });
                    id
                }
                // Idle cannot meet a traced value; treat it as capturing.
                Phase::Capture | Phase::Idle => hash,
            }
        })
    }

    /// Records an operation, or returns the node that already computes it (common
    /// subexpressions share one node).
    #[cold]
    fn push(op: Op, p: i32, a: u64, b: u64) -> u64 {
        STATE.with(|s| {
            let mut s = s.borrow_mut();
            let s = &mut *s;
            let key = (op as u8, p, a as u32, b as u32);
            if let Some(&id) = s.seen.get(&key) {
                return id as u64;
            }
            let ha = s.nodes.get(a as usize).map_or(0, |n| n.hash);
            let hb = s.nodes.get(b as usize).map_or(0, |n| n.hash);
            let id = s.nodes.len() as u64;
            s.nodes.push(RNode {
                op,
                p,
                a: a as u32,
                b: b as u32,
                hash: node_hash(op, p, ha, hb),
            });
            s.seen.insert(key, id as u32);
            id
        })
    }

    #[inline(always)]
    fn unary(self, op: Op, p: i32) -> Self {
        Traced {
            v: eval(op, p, self.v, 0.0),
            tag: Self::unary_tag(self.tag, op, p),
        }
    }

    #[inline(always)]
    fn unary_tag(tag: u64, op: Op, p: i32) -> u64 {
        if tag == LIT {
            LIT
        } else if tag & CAPTURED != 0 {
            node_hash(op, p, tag, 0)
        } else {
            Self::push(op, p, tag, u32::MAX as u64)
        }
    }

    #[inline(always)]
    fn binary(self, other: Self, op: Op) -> Self {
        let v = eval(op, 0, self.v, other.v);
        let (ta, tb) = (self.tag, other.tag);
        let tag = if ta == LIT && tb == LIT {
            LIT
        } else if (ta & tb & CAPTURED) != 0 && ta != LIT && tb != LIT {
            node_hash(op, 0, ta, tb)
        } else {
            Self::binary_slow(op, self, other)
        };
        Traced { v, tag }
    }

    /// A constant meets a traced value (or a recorded value meets anything). Multiplying by
    /// 0 or ±1, adding 0 and dividing by 1 are structure, not operations: they put no node on
    /// the tape (the value is still computed in full, so a NaN stays a NaN). Whether a
    /// constant is 0 or 1 is part of the structure, so a constant that becomes 0 later
    /// selects another tape.
    #[inline]
    fn binary_slow(op: Op, a: Self, b: Self) -> u64 {
        let (la, lb) = (a.tag == LIT, b.tag == LIT);
        match op {
            Op::Mul if la || lb => {
                let (c, t) = if la { (a.v, b.tag) } else { (b.v, a.tag) };
                if c == 0.0 {
                    return LIT;
                } else if c == 1.0 {
                    return t;
                } else if c == -1.0 {
                    return Self::unary_tag(t, Op::Neg, 0);
                }
            }
            Op::Add if la && a.v == 0.0 => return b.tag,
            Op::Add | Op::Sub if lb && b.v == 0.0 => return a.tag,
            Op::Sub if la && a.v == 0.0 => return Self::unary_tag(b.tag, Op::Neg, 0),
            Op::Div if lb && b.v == 1.0 => return a.tag,
            Op::Div if la && a.v == 0.0 => return LIT,
            _ => {}
        }
        let ta = if la { Self::lift(a.v) } else { a.tag };
        let tb = if lb { Self::lift(b.v) } else { b.tag };
        if ta & CAPTURED != 0 {
            node_hash(op, 0, ta, tb)
        } else {
            Self::push(op, 0, ta, tb)
        }
    }
}

// ---------------------------------------------------------------- arithmetic

macro_rules! binop {
    ($tr:ident, $f:ident, $atr:ident, $af:ident, $op:expr) => {
        impl $tr for Traced {
            type Output = Traced;
            #[inline(always)]
            fn $f(self, o: Traced) -> Traced {
                self.binary(o, $op)
            }
        }
        impl $tr<f64> for Traced {
            type Output = Traced;
            #[inline(always)]
            fn $f(self, o: f64) -> Traced {
                self.binary(Traced::constant(o), $op)
            }
        }
        impl $atr for Traced {
            #[inline(always)]
            fn $af(&mut self, o: Traced) {
                *self = self.binary(o, $op);
            }
        }
        impl $atr<f64> for Traced {
            #[inline(always)]
            fn $af(&mut self, o: f64) {
                *self = self.binary(Traced::constant(o), $op);
            }
        }
    };
}
binop!(Add, add, AddAssign, add_assign, Op::Add);
binop!(Sub, sub, SubAssign, sub_assign, Op::Sub);
binop!(Mul, mul, MulAssign, mul_assign, Op::Mul);
binop!(Div, div, DivAssign, div_assign, Op::Div);
binop!(Rem, rem, RemAssign, rem_assign, Op::Rem);

impl Neg for Traced {
    type Output = Traced;
    #[inline(always)]
    fn neg(self) -> Traced {
        self.unary(Op::Neg, 0)
    }
}

impl From<f64> for Traced {
    #[inline(always)]
    fn from(v: f64) -> Self {
        Traced::constant(v)
    }
}

// Comparisons look at values only; a branch that changes the operations changes the
// structural hash, so it is caught by the tape lookup, not here.
impl PartialEq for Traced {
    #[inline(always)]
    fn eq(&self, o: &Self) -> bool {
        self.v == o.v
    }
}

impl PartialOrd for Traced {
    #[inline(always)]
    fn partial_cmp(&self, o: &Self) -> Option<std::cmp::Ordering> {
        self.v.partial_cmp(&o.v)
    }
}

impl fmt::Display for Traced {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        fmt::Display::fmt(&self.v, f)
    }
}

impl num_traits::Zero for Traced {
    #[inline(always)]
    fn zero() -> Self {
        Traced::constant(0.0)
    }
    #[inline(always)]
    fn is_zero(&self) -> bool {
        self.v == 0.0
    }
}

impl num_traits::One for Traced {
    #[inline(always)]
    fn one() -> Self {
        Traced::constant(1.0)
    }
}

impl num_traits::Num for Traced {
    type FromStrRadixErr = num_traits::ParseFloatError;
    fn from_str_radix(s: &str, radix: u32) -> Result<Self, Self::FromStrRadixErr> {
        <f64 as num_traits::Num>::from_str_radix(s, radix).map(Traced::constant)
    }
}

impl num_traits::Signed for Traced {
    #[inline]
    fn abs(&self) -> Self {
        self.unary(Op::Abs, 0)
    }
    #[inline]
    fn abs_sub(&self, o: &Self) -> Self {
        if self.v <= o.v {
            Traced::constant(0.0)
        } else {
            *self - *o
        }
    }
    #[inline]
    fn signum(&self) -> Self {
        self.unary(Op::Signum, 0)
    }
    #[inline]
    fn is_positive(&self) -> bool {
        self.v > 0.0
    }
    #[inline]
    fn is_negative(&self) -> bool {
        self.v < 0.0
    }
}

impl num_traits::FromPrimitive for Traced {
    fn from_i64(n: i64) -> Option<Self> {
        Some(Traced::constant(n as f64))
    }
    fn from_u64(n: u64) -> Option<Self> {
        Some(Traced::constant(n as f64))
    }
    fn from_f64(n: f64) -> Option<Self> {
        Some(Traced::constant(n))
    }
}

impl approx::AbsDiffEq for Traced {
    type Epsilon = Traced;
    fn default_epsilon() -> Self {
        Traced::constant(f64::EPSILON)
    }
    fn abs_diff_eq(&self, o: &Self, eps: Self) -> bool {
        self.v.abs_diff_eq(&o.v, eps.v)
    }
}

impl approx::RelativeEq for Traced {
    fn default_max_relative() -> Self {
        Traced::constant(f64::EPSILON)
    }
    fn relative_eq(&self, o: &Self, eps: Self, max_relative: Self) -> bool {
        self.v.relative_eq(&o.v, eps.v, max_relative.v)
    }
}

impl approx::UlpsEq for Traced {
    fn default_max_ulps() -> u32 {
        4
    }
    fn ulps_eq(&self, o: &Self, eps: Self, max_ulps: u32) -> bool {
        self.v.ulps_eq(&o.v, eps.v, max_ulps)
    }
}

impl simba::simd::SimdValue for Traced {
    const LANES: usize = 1;
    type Element = Traced;
    type SimdBool = bool;
    #[inline(always)]
    fn splat(val: Self) -> Self {
        val
    }
    #[inline(always)]
    fn extract(&self, _: usize) -> Self {
        *self
    }
    #[inline(always)]
    unsafe fn extract_unchecked(&self, _: usize) -> Self {
        *self
    }
    #[inline(always)]
    fn replace(&mut self, _: usize, val: Self) {
        *self = val
    }
    #[inline(always)]
    unsafe fn replace_unchecked(&mut self, _: usize, val: Self) {
        *self = val
    }
    #[inline(always)]
    fn select(self, cond: bool, other: Self) -> Self {
        if cond {
            self
        } else {
            other
        }
    }
}

impl simba::scalar::SubsetOf<Traced> for Traced {
    #[inline(always)]
    fn to_superset(&self) -> Traced {
        *self
    }
    #[inline(always)]
    fn from_superset_unchecked(element: &Traced) -> Self {
        *element
    }
    #[inline(always)]
    fn is_in_subset(_: &Traced) -> bool {
        true
    }
}

impl simba::scalar::SupersetOf<f64> for Traced {
    #[inline(always)]
    fn is_in_subset(&self) -> bool {
        true
    }
    #[inline(always)]
    fn to_subset_unchecked(&self) -> f64 {
        self.v
    }
    #[inline(always)]
    fn from_subset(element: &f64) -> Self {
        Traced::constant(*element)
    }
}

impl simba::scalar::SupersetOf<f32> for Traced {
    #[inline(always)]
    fn is_in_subset(&self) -> bool {
        true
    }
    #[inline(always)]
    fn to_subset_unchecked(&self) -> f32 {
        self.v as f32
    }
    #[inline(always)]
    fn from_subset(element: &f32) -> Self {
        Traced::constant(*element as f64)
    }
}

impl simba::scalar::Field for Traced {}

macro_rules! unary_fns {
    ($($f:ident => $op:expr),* $(,)?) => {
        $(
            #[inline]
            fn $f(self) -> Self {
                self.unary($op, 0)
            }
        )*
    };
}

impl ComplexField for Traced {
    type RealField = Traced;
    #[inline(always)]
    fn from_real(re: Self) -> Self {
        re
    }
    #[inline(always)]
    fn real(self) -> Self {
        self
    }
    #[inline(always)]
    fn imaginary(self) -> Self {
        Traced::constant(0.0)
    }
    #[inline]
    fn modulus(self) -> Self {
        self.unary(Op::Abs, 0)
    }
    #[inline]
    fn modulus_squared(self) -> Self {
        self * self
    }
    #[inline]
    fn argument(self) -> Self {
        if self.v >= 0.0 {
            Traced::constant(0.0)
        } else {
            Traced::constant(std::f64::consts::PI)
        }
    }
    #[inline]
    fn norm1(self) -> Self {
        self.unary(Op::Abs, 0)
    }
    #[inline(always)]
    fn scale(self, factor: Self) -> Self {
        self * factor
    }
    #[inline(always)]
    fn unscale(self, factor: Self) -> Self {
        self / factor
    }
    #[inline(always)]
    fn mul_add(self, a: Self, b: Self) -> Self {
        // As num-dual: unfused.
        self * a + b
    }
    #[inline]
    fn abs(self) -> Self {
        self.unary(Op::Abs, 0)
    }
    #[inline]
    fn hypot(self, other: Self) -> Self {
        self.binary(other, Op::Hypot)
    }
    #[inline]
    fn recip(self) -> Self {
        Traced::constant(1.0) / self
    }
    #[inline(always)]
    fn conjugate(self) -> Self {
        self
    }
    #[inline]
    fn sin_cos(self) -> (Self, Self) {
        (self.sin(), self.cos())
    }
    #[inline]
    fn log(self, base: Self) -> Self {
        self.ln() / base.ln()
    }
    #[inline]
    fn powi(self, n: i32) -> Self {
        self.unary(Op::Powi, n)
    }
    #[inline]
    fn powf(self, n: Self) -> Self {
        self.binary(n, Op::Powf)
    }
    #[inline]
    fn powc(self, n: Self) -> Self {
        self.binary(n, Op::Powf)
    }
    #[inline]
    fn is_finite(&self) -> bool {
        self.v.is_finite()
    }
    #[inline]
    fn try_sqrt(self) -> Option<Self> {
        (self.v >= 0.0).then(|| self.sqrt())
    }
    #[inline]
    fn signum(self) -> Self {
        self.unary(Op::Signum, 0)
    }
    unary_fns! {
        floor => Op::Floor, ceil => Op::Ceil, round => Op::Round, trunc => Op::Trunc,
        fract => Op::Fract, sin => Op::Sin, cos => Op::Cos, tan => Op::Tan, asin => Op::Asin,
        acos => Op::Acos, atan => Op::Atan, sinh => Op::Sinh, cosh => Op::Cosh,
        tanh => Op::Tanh, asinh => Op::Asinh, acosh => Op::Acosh, atanh => Op::Atanh,
        log2 => Op::Log2, log10 => Op::Log10, ln => Op::Ln, ln_1p => Op::Ln1p,
        sqrt => Op::Sqrt, exp => Op::Exp, exp2 => Op::Exp2, exp_m1 => Op::ExpM1,
        cbrt => Op::Cbrt,
    }
}

macro_rules! consts {
    ($($f:ident),* $(,)?) => {
        $(
            #[inline(always)]
            fn $f() -> Self {
                Traced::constant(<f64 as RealField>::$f())
            }
        )*
    };
}

impl RealField for Traced {
    #[inline]
    fn is_sign_positive(&self) -> bool {
        self.v.is_sign_positive()
    }
    #[inline]
    fn is_sign_negative(&self) -> bool {
        self.v.is_sign_negative()
    }
    #[inline]
    fn copysign(self, sign: Self) -> Self {
        self.binary(sign, Op::Copysign)
    }
    #[inline]
    fn max(self, other: Self) -> Self {
        self.binary(other, Op::Max)
    }
    #[inline]
    fn min(self, other: Self) -> Self {
        self.binary(other, Op::Min)
    }
    #[inline]
    fn clamp(self, min: Self, max: Self) -> Self {
        RealField::min(RealField::max(self, min), max)
    }
    #[inline]
    fn atan2(self, other: Self) -> Self {
        self.binary(other, Op::Atan2)
    }
    fn min_value() -> Option<Self> {
        Some(Traced::constant(f64::MIN))
    }
    fn max_value() -> Option<Self> {
        Some(Traced::constant(f64::MAX))
    }
    consts!(
        pi,
        two_pi,
        frac_pi_2,
        frac_pi_3,
        frac_pi_4,
        frac_pi_6,
        frac_pi_8,
        frac_1_pi,
        frac_2_pi,
        frac_2_sqrt_pi,
        e,
        log2_e,
        log10_e,
        ln_2,
        ln_10,
    );
}

impl Scalar for Traced {
    #[inline(always)]
    fn value(&self) -> f64 {
        self.v
    }
}

// ---------------------------------------------------------------- tapes

/// One node of the value pass.
#[derive(Clone, Copy, Debug)]
struct VNode {
    op: Op,
    p: i32,
    a: u32,
    b: u32,
}

/// One step of a chunk's forward pass: `d[dst] = ∂a · d[a] + ∂b · d[b]` with the partials of
/// `node`; slot 0 holds zeros and stands for an argument that does not depend on the chunk.
#[derive(Clone, Copy, Debug)]
struct Step {
    dst: u32,
    a: u32,
    b: u32,
    node: u32,
}

/// The forward pass for one chunk of `LANES` variables.
#[derive(Debug)]
struct Chunk {
    /// Variable of each lane (`u32::MAX`: unused lane).
    vars: [u32; LANES],
    /// `(slot, lane)` of each variable's input node.
    seeds: Vec<(u32, u32)>,
    steps: Vec<Step>,
    /// Slot of each output (0: the output does not depend on this chunk).
    outputs: Vec<u32>,
    slots: usize,
    /// Nodes of the tape (bound of every `Step::node`).
    nodes: usize,
}

impl Chunk {
    /// Panics unless every index of the steps is within the chunk's bounds, which the
    /// forward pass relies on.
    fn check(&self) {
        let ok = self.steps.iter().all(|st| {
            st.a < self.slots as u32
                && st.b < self.slots as u32
                && st.dst < self.slots as u32
                && (st.node as usize) < self.nodes
        }) && self
            .seeds
            .iter()
            .all(|&(s, l)| s < self.slots as u32 && l < LANES as u32)
            && self.outputs.iter().all(|&o| o < self.slots as u32);
        assert!(ok, "tape chunk with an index out of bounds");
    }
}

/// Multiplications of vertex elimination in three orders ([`Tape::elimination_costs`]).
#[doc(hidden)]
#[derive(Clone, Copy, Debug, Default)]
pub struct EliminationCosts {
    pub forward: usize,
    pub reverse: usize,
    pub markowitz: usize,
    /// Structurally nonzero entries of the Jacobian.
    pub jacobian_entries: usize,
}

/// A recorded function, ready to differentiate. Immutable; shared by all threads.
#[derive(Debug)]
pub struct Tape {
    key: u64,
    /// `None`: this structure could not be taped (too many variables); use dual numbers.
    body: Option<Body>,
}

#[derive(Debug)]
struct Body {
    /// Σ over operation nodes of the number of variables each depends on (if ≤ 64 variables).
    entries: usize,
    nodes: Vec<VNode>,
    outputs: Vec<u32>,
    chunks: Vec<Chunk>,
    slots: usize,
}

impl Tape {
    /// Nodes after folding and dropping the unused (0 for a refused structure).
    pub fn len(&self) -> usize {
        self.body.as_ref().map_or(0, |b| b.nodes.len())
    }

    /// Whether the tape has no nodes.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Forward-pass steps summed over all chunks (the derivative work per call).
    pub fn steps(&self) -> usize {
        self.body
            .as_ref()
            .map_or(0, |b| b.chunks.iter().map(|c| c.steps.len()).sum())
    }

    /// Derivative slots the largest chunk's forward pass keeps (for profiling).
    #[doc(hidden)]
    pub fn slots(&self) -> usize {
        self.body.as_ref().map_or(0, |b| b.slots)
    }

    /// Σ over operation nodes of the number of variables each depends on (for profiling).
    #[doc(hidden)]
    pub fn entries(&self) -> usize {
        self.body.as_ref().map_or(0, |b| b.entries)
    }

    /// How many nodes of each operation the tape holds (for profiling).
    #[doc(hidden)]
    pub fn histogram(&self) -> Vec<(String, usize)> {
        let mut h: Vec<(String, usize)> = Vec::new();
        for nd in self.body.iter().flat_map(|b| b.nodes.iter()) {
            let name = format!("{:?}", nd.op);
            match h.iter_mut().find(|e| e.0 == name) {
                Some(e) => e.1 += 1,
                None => h.push((name, 1)),
            }
        }
        h
    }

    /// Scalar multiplications that vertex elimination on this tape's linearised graph
    /// would take in three orders (for profiling; quadratic in the tape's length).
    ///
    /// Eliminating an intermediate node `v` adds `c_jv c_vi` to the edge `i → j` for every
    /// predecessor `i` and successor `j`: `|pred(v)| · |succ(v)|` multiplications. The
    /// forward order is what forward mode does with one direction per variable, the
    /// reverse order what reverse mode does with one adjoint per output; Markowitz order
    /// eliminates the node of smallest `|pred| · |succ|` first.
    #[doc(hidden)]
    pub fn elimination_costs(&self) -> EliminationCosts {
        use std::collections::BTreeSet;
        let Some(b) = self.body.as_ref() else {
            return EliminationCosts::default();
        };
        let (n, no) = (b.nodes.len(), b.outputs.len());
        // Nodes that depend on a variable; the rest have zero derivatives.
        let mut active = vec![false; n];
        for (k, nd) in b.nodes.iter().enumerate() {
            active[k] = match nd.op {
                Op::Input => true,
                Op::Const => false,
                _ => active[nd.a as usize] || (nd.b != u32::MAX && active[nd.b as usize]),
            };
        }
        type Graph = (Vec<BTreeSet<usize>>, Vec<BTreeSet<usize>>);
        // Each output gets a sink of its own (an output may also feed other nodes).
        let graph = || -> Graph {
            let mut pred = vec![BTreeSet::new(); n + no];
            let mut succ = vec![BTreeSet::new(); n + no];
            let mut edge = |p: usize, s: usize| {
                pred[s].insert(p);
                succ[p].insert(s);
            };
            for (k, nd) in b.nodes.iter().enumerate() {
                if active[k] && nd.op != Op::Input {
                    for p in [nd.a, nd.b] {
                        if p != u32::MAX && active[p as usize] {
                            edge(p as usize, k);
                        }
                    }
                }
            }
            for (i, &o) in b.outputs.iter().enumerate() {
                if active[o as usize] {
                    edge(o as usize, n + i);
                }
            }
            (pred, succ)
        };
        let eliminate = |(pred, succ): &mut Graph, v: usize| {
            let ps: Vec<usize> = std::mem::take(&mut pred[v]).into_iter().collect();
            let ss: Vec<usize> = std::mem::take(&mut succ[v]).into_iter().collect();
            for &p in &ps {
                succ[p].remove(&v);
            }
            for &s in &ss {
                pred[s].remove(&v);
                for &p in &ps {
                    pred[s].insert(p);
                    succ[p].insert(s);
                }
            }
            ps.len() * ss.len()
        };
        let inner: Vec<usize> = (0..n)
            .filter(|&k| active[k] && b.nodes[k].op != Op::Input)
            .collect();
        let mut g = graph();
        let forward = inner.iter().map(|&v| eliminate(&mut g, v)).sum();
        let mut g = graph();
        let reverse = inner.iter().rev().map(|&v| eliminate(&mut g, v)).sum();
        let mut g = graph();
        let mut left: BTreeSet<usize> = inner.iter().copied().collect();
        let mut markowitz = 0;
        while let Some(v) = left
            .iter()
            .copied()
            .min_by_key(|&v| g.0[v].len() * g.1[v].len())
        {
            left.remove(&v);
            markowitz += eliminate(&mut g, v);
        }
        let jacobian_entries = (0..no).map(|i| g.0[n + i].len()).sum();
        EliminationCosts {
            forward,
            reverse,
            markowitz,
            jacobian_entries,
        }
    }

    fn build(key: u64, nodes: &[RNode], outputs: &[u32], n_vars: usize) -> Tape {
        let n_chunks = n_vars.div_ceil(LANES).max(1);
        if n_chunks > 64 {
            return Tape { key, body: None };
        }
        // Live nodes: those an output depends on.
        let n = nodes.len();
        let mut live = vec![false; n];
        for &o in outputs {
            live[o as usize] = true;
        }
        for i in (0..n).rev() {
            if live[i] {
                let nd = nodes[i];
                if !matches!(nd.op, Op::Input | Op::Const) {
                    live[nd.a as usize] = true;
                    if (nd.b as usize) < n {
                        live[nd.b as usize] = true;
                    }
                }
            }
        }
        // Variable dependencies (≤ 64 variables), for statistics and the layout.
        let mut vmask = vec![0u64; n];
        let mut entries = 0;
        if n_vars <= 64 {
            for i in 0..n {
                if !live[i] {
                    continue;
                }
                let nd = nodes[i];
                match nd.op {
                    Op::Input => vmask[i] = 1 << nd.p,
                    Op::Const => {}
                    _ => {
                        vmask[i] = vmask[nd.a as usize];
                        if (nd.b as usize) < n {
                            vmask[i] |= vmask[nd.b as usize];
                        }
                        entries += vmask[i].count_ones() as usize;
                    }
                }
            }
        }
        let (var_chunk, var_lane) = layout(&vmask, nodes, &live, n_vars, n_chunks);
        let chunk_of = |var: usize| var_chunk[var];
        // Chunk dependencies and depth of every live node.
        let mut deps = vec![0u64; n];
        let mut level = vec![0u32; n];
        for i in 0..n {
            if !live[i] {
                continue;
            }
            let nd = nodes[i];
            match nd.op {
                Op::Input => deps[i] = 1 << chunk_of(nd.p as usize),
                Op::Const => {}
                _ => {
                    let (a, b) = (nd.a as usize, nd.b as usize);
                    deps[i] = deps[a];
                    level[i] = level[a] + 1;
                    if b < n {
                        deps[i] |= deps[b];
                        level[i] = level[i].max(level[b] + 1);
                    }
                }
            }
        }
        // New order: by depth, then operation, so that the value pass meets long runs of
        // one operation (its branch predicts) while staying topological.
        let mut order: Vec<u32> = (0..n as u32).filter(|&i| live[i as usize]).collect();
        order.sort_by_key(|&i| (level[i as usize], nodes[i as usize].op, i));
        let mut new_id = vec![u32::MAX; n];
        for (k, &i) in order.iter().enumerate() {
            new_id[i as usize] = k as u32;
        }
        let vnodes: Vec<VNode> = order
            .iter()
            .map(|&i| {
                let nd = nodes[i as usize];
                let map = |x: u32| {
                    if (x as usize) < n {
                        new_id[x as usize]
                    } else {
                        u32::MAX
                    }
                };
                match nd.op {
                    Op::Input | Op::Const => VNode {
                        op: nd.op,
                        p: nd.p,
                        a: 0,
                        b: 0,
                    },
                    _ => VNode {
                        op: nd.op,
                        p: nd.p,
                        a: map(nd.a),
                        b: map(nd.b),
                    },
                }
            })
            .collect();
        let new_deps: Vec<u64> = order.iter().map(|&i| deps[i as usize]).collect();
        let new_outputs: Vec<u32> = outputs.iter().map(|&o| new_id[o as usize]).collect();
        let mut chunks = Vec::with_capacity(n_chunks);
        let mut max_slots = 1;
        for c in 0..n_chunks {
            let bit = 1u64 << c;
            let mut slot = vec![0u32; vnodes.len()];
            let mut next = 1u32;
            let mut seeds = Vec::new();
            let mut steps = Vec::new();
            for (k, nd) in vnodes.iter().enumerate() {
                if new_deps[k] & bit == 0 {
                    continue;
                }
                slot[k] = next;
                next += 1;
                match nd.op {
                    Op::Input => seeds.push((slot[k], var_lane[nd.p as usize] as u32)),
                    Op::Const => {}
                    _ => steps.push(Step {
                        dst: slot[k],
                        a: slot[nd.a as usize],
                        b: if nd.b == u32::MAX {
                            0
                        } else {
                            slot[nd.b as usize]
                        },
                        node: k as u32,
                    }),
                }
            }
            let mut vars = [u32::MAX; LANES];
            for var in 0..n_vars {
                if var_chunk[var] == c {
                    vars[var_lane[var]] = var as u32;
                }
            }
            let mut outputs: Vec<u32> = new_outputs.iter().map(|&o| slot[o as usize]).collect();
            let used = reuse_slots(&mut seeds, &mut steps, &mut outputs, next as usize);
            max_slots = max_slots.max(used);
            let chunk = Chunk {
                vars,
                seeds,
                steps,
                outputs,
                slots: used,
                nodes: vnodes.len(),
            };
            chunk.check();
            chunks.push(chunk);
        }
        Tape {
            key,
            body: Some(Body {
                entries,
                nodes: vnodes,
                outputs: new_outputs,
                chunks,
                slots: max_slots,
            }),
        }
    }
}

/// Gives the slots of a chunk's forward pass back once their last reader has run, so that
/// the derivative parts in flight stay in the first-level cache (a slot per node would span
/// ~100 kB per chunk on HyQ's flow). Slot 0 stays the zero slot; outputs keep theirs to the
/// end. Returns the number of slots used.
fn reuse_slots(
    seeds: &mut [(u32, u32)],
    steps: &mut [Step],
    outputs: &mut [u32],
    n_virtual: usize,
) -> usize {
    const NEVER: usize = usize::MAX;
    // Last step reading each virtual slot (outputs: never freed).
    let mut last = vec![0usize; n_virtual];
    let mut read = vec![false; n_virtual];
    for (i, st) in steps.iter().enumerate() {
        for v in [st.a, st.b] {
            last[v as usize] = i;
            read[v as usize] = true;
        }
    }
    for &o in outputs.iter() {
        last[o as usize] = NEVER;
        read[o as usize] = true;
    }
    let mut phys = vec![0u32; n_virtual];
    let mut free: Vec<u32> = Vec::new();
    let mut next = 1u32;
    let mut alloc = |free: &mut Vec<u32>| {
        free.pop().unwrap_or_else(|| {
            next += 1;
            next - 1
        })
    };
    for seed in seeds.iter_mut() {
        let p = alloc(&mut free);
        phys[seed.0 as usize] = p;
        seed.0 = p;
    }
    for (i, st) in steps.iter_mut().enumerate() {
        let (a, b, dst) = (st.a as usize, st.b as usize, st.dst as usize);
        st.a = phys[a];
        st.b = phys[b];
        // The step reads both operands before it writes: its destination may take the slot
        // of an operand read here for the last time.
        for v in [a, b] {
            if v != 0 && last[v] == i && read[v] {
                read[v] = false;
                free.push(phys[v]);
            }
        }
        let p = alloc(&mut free);
        phys[dst] = p;
        st.dst = p;
        if !read[dst] {
            // Never read (a dead end within this chunk): its slot is free again at once.
            free.push(p);
        }
    }
    for o in outputs.iter_mut() {
        *o = phys[*o as usize];
    }
    next as usize
}

/// Which chunk and lane each variable gets: variables that the same nodes depend on share a
/// chunk, so that a node touches as few chunks as possible (its forward-pass work is one step
/// per chunk it depends on). Local search by swapping variables between chunks, from the
/// natural order; the natural order itself when there are more than 64 variables.
fn layout(
    vmask: &[u64],
    nodes: &[RNode],
    live: &[bool],
    n_vars: usize,
    n_chunks: usize,
) -> (Vec<usize>, Vec<usize>) {
    let mut chunk: Vec<usize> = (0..n_vars).map(|j| j / LANES).collect();
    if n_vars <= 64 && n_chunks > 1 {
        // Distinct dependency sets with their multiplicities.
        let mut counts: HashMap<u64, usize> = HashMap::new();
        for (i, nd) in nodes.iter().enumerate() {
            if live[i] && !matches!(nd.op, Op::Input | Op::Const) && vmask[i] != 0 {
                *counts.entry(vmask[i]).or_insert(0) += 1;
            }
        }
        let masks: Vec<(u64, usize)> = counts.into_iter().collect();
        let cost = |chunk: &[usize]| -> usize {
            let mut cm = [0u64; 64];
            for (j, &c) in chunk.iter().enumerate() {
                cm[c] |= 1 << j;
            }
            masks
                .iter()
                .map(|&(m, k)| k * cm[..n_chunks].iter().filter(|&&c| m & c != 0).count())
                .sum()
        };
        let mut best = cost(&chunk);
        for _sweep in 0..4 {
            let mut improved = false;
            for a in 0..n_vars {
                for b in a + 1..n_vars {
                    if chunk[a] == chunk[b] {
                        continue;
                    }
                    chunk.swap(a, b);
                    let c = cost(&chunk);
                    if c < best {
                        best = c;
                        improved = true;
                    } else {
                        chunk.swap(a, b);
                    }
                }
            }
            if !improved {
                break;
            }
        }
    }
    let mut lane = vec![0; n_vars];
    let mut used = vec![0; n_chunks];
    for j in 0..n_vars {
        lane[j] = used[chunk[j]];
        used[chunk[j]] += 1;
    }
    (chunk, lane)
}

/// The tapes of one function, one per structure seen (at most [`MAX_VARIANTS`]).
///
/// `#[ocs::system]` puts one in a `static` per model function. Reading takes no lock;
/// recording a new structure takes a mutex once.
pub struct TapeCache {
    slots: [OnceLock<Tape>; MAX_VARIANTS],
    insert: Mutex<()>,
}

impl Default for TapeCache {
    fn default() -> Self {
        Self::new()
    }
}

impl TapeCache {
    /// An empty cache.
    pub const fn new() -> Self {
        TapeCache {
            slots: [const { OnceLock::new() }; MAX_VARIANTS],
            insert: Mutex::new(()),
        }
    }

    /// The tape recorded for structure `key`, if any.
    #[inline]
    fn find(&self, key: u64) -> Option<&Tape> {
        for s in &self.slots {
            match s.get() {
                Some(t) if t.key == key => return Some(t),
                Some(_) => {}
                None => return None,
            }
        }
        None
    }

    /// Stores a tape; `None` when the cache is full.
    fn insert(&self, tape: Tape) -> Option<&Tape> {
        let _guard = self.insert.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(t) = self.find(tape.key) {
            return Some(t);
        }
        let slot = self.slots.iter().find(|s| s.get().is_none())?;
        let _ = slot.set(tape);
        slot.get()
    }

    /// Number of structures recorded so far.
    pub fn variants(&self) -> usize {
        self.slots.iter().take_while(|s| s.get().is_some()).count()
    }

    /// The tapes recorded so far (for inspection and tests).
    pub fn tapes(&self) -> impl Iterator<Item = &Tape> {
        self.slots.iter().map_while(|s| s.get())
    }
}

/// Per-thread buffers of the value and forward passes; they grow to the largest tape once.
struct Scratch {
    vals: Vec<f64>,
    parts: Vec<[f64; 2]>,
    d: Vec<[f64; LANES]>,
    z: Vec<f64>,
}

thread_local! {
    static SCRATCH: RefCell<Scratch> = const {
        RefCell::new(Scratch { vals: Vec::new(), parts: Vec::new(), d: Vec::new(), z: Vec::new() })
    };
}

/// Resets the thread's state for a new run in `phase` (also after a panic in a user function).
fn begin(phase: Phase) {
    STATE.with(|s| {
        let mut s = s.borrow_mut();
        s.phase = phase;
        s.nodes.clear();
        s.consts.clear();
        s.seen.clear();
    });
}

fn end() {
    STATE.with(|s| s.borrow_mut().phase = Phase::Idle);
}

/// The start of a structure's key: output count, overflow and variable count.
#[inline]
fn key_of(count: usize, overflow: usize, n_vars: usize) -> u64 {
    mix(0x1234_5678 ^ ((count as u64) << 32) ^ ((overflow as u64) << 16)) ^ n_vars as u64
}

/// Values and first derivatives of `F` at `(x, u)` from its tape, with the contract of
/// [`ad::jacobian`](crate::ad::jacobian). Returns `None` (having called nothing but
/// possibly `value`) when this structure has no tape and the cache is full, or cannot be
/// taped; the caller then uses dual numbers.
#[inline]
pub fn jacobian<F, const NX: usize, const NU: usize>(
    cache: &TapeCache,
    f: &F,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    mut value: impl FnMut(usize, f64),
    mut deriv: impl FnMut(usize, usize, f64),
) -> Option<(usize, usize)>
where
    F: XuFunction<NX, NU>,
{
    let (key, count, overflow) = capture(f, x, u, &mut value)?;
    let tape = match cache.find(key) {
        Some(t) => t,
        None => {
            let t = cache.insert(record(f, x, u, key))?;
            // Recording replaced the captured constants: capture them again.
            capture(f, x, u, &mut |_, _| {})?;
            t
        }
    };
    let body = tape.body.as_ref()?;
    SCRATCH.with(|sc| {
        let mut sc = sc.borrow_mut();
        let sc = &mut *sc;
        let n = body.nodes.len();
        if sc.vals.len() < n {
            sc.vals.resize(n, 0.0);
            sc.parts.resize(n, [0.0; 2]);
        }
        if sc.d.len() < body.slots {
            sc.d.resize(body.slots, [0.0; LANES]);
        }
        sc.z.clear();
        sc.z.extend(x.iter().chain(u.iter()).copied());
        STATE.with(|s| {
            let s = s.borrow();
            value_pass(&body.nodes, &sc.z, &s.consts, &mut sc.vals, &mut sc.parts);
        });
        let _ = &body.outputs;
        for chunk in &body.chunks {
            forward_pass(chunk, &sc.parts, &mut sc.d);
            for (i, &s) in chunk.outputs.iter().enumerate().take(count) {
                let d = &sc.d[s as usize];
                for (l, &var) in chunk.vars.iter().enumerate() {
                    if var != u32::MAX {
                        deriv(i, var as usize, if s == 0 { 0.0 } else { d[l] });
                    }
                }
            }
        }
    });
    Some((count, overflow))
}

/// Runs `f` on captured values: reports the outputs' values, leaves the constants in the
/// thread's state and returns the structure's key, the output count and the overflow.
#[inline]
fn capture<F, const NX: usize, const NU: usize>(
    f: &F,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    value: &mut impl FnMut(usize, f64),
) -> Option<(u64, usize, usize)>
where
    F: XuFunction<NX, NU>,
{
    begin(Phase::Capture);
    let xt: SVector<Traced, NX> = SVector::from_fn(|j, _| Traced {
        v: x[j],
        tag: leaf_hash(Op::Input, j),
    });
    let ut: SVector<Traced, NU> = SVector::from_fn(|j, _| Traced {
        v: u[j],
        tag: leaf_hash(Op::Input, NX + j),
    });
    let y = f.eval(&xt, &ut);
    let count = y.count();
    let overflow = y.overflow();
    let mut ok = true;
    let mut key = key_of(count, overflow, NX + NU);
    for i in 0..count {
        let yi = y.get(i);
        value(i, yi.v);
        let h = match yi.tag {
            LIT => Traced::lift(yi.v),
            t if t & CAPTURED != 0 => t,
            _ => {
                ok = false;
                0
            }
        };
        key = mix(key ^ h);
    }
    let n_consts = STATE.with(|s| s.borrow().consts.len());
    end();
    ok.then(|| (mix(key ^ ((n_consts as u64) << 1)), count, overflow))
}

/// Records `f` at `(x, u)` into a tape with the given key.
#[cold]
fn record<F, const NX: usize, const NU: usize>(
    f: &F,
    x: &SVector<f64, NX>,
    u: &SVector<f64, NU>,
    key: u64,
) -> Tape
where
    F: XuFunction<NX, NU>,
{
    begin(Phase::Record);
    let input = |j: usize, v: f64| {
        let id = STATE.with(|s| {
            let mut s = s.borrow_mut();
            let id = s.nodes.len() as u64;
            s.nodes.push(RNode {
                op: Op::Input,
                p: j as i32,
                a: 0,
                b: 0,
                hash: leaf_hash(Op::Input, j),
            });
            id
        });
        Traced { v, tag: id }
    };
    let xt: SVector<Traced, NX> = SVector::from_fn(|j, _| input(j, x[j]));
    let ut: SVector<Traced, NU> = SVector::from_fn(|j, _| input(NX + j, u[j]));
    let y = f.eval(&xt, &ut);
    let outputs: Vec<u32> = (0..y.count())
        .map(|i| {
            let yi = y.get(i);
            let t = if yi.tag == LIT {
                Traced::lift(yi.v)
            } else {
                yi.tag
            };
            t as u32
        })
        .collect();
    let tape = STATE.with(|s| {
        let s = s.borrow();
        Tape::build(key, &s.nodes, &outputs, NX + NU)
    });
    // Recording's map is large and only needed while recording.
    STATE.with(|s| s.borrow_mut().seen = HashMap::default());
    end();
    tape
}

/// Values and local partials of every node.
#[inline(never)]
fn value_pass(
    nodes: &[VNode],
    z: &[f64],
    consts: &[f64],
    vals: &mut [f64],
    parts: &mut [[f64; 2]],
) {
    for (k, nd) in nodes.iter().enumerate() {
        let (v, pa, pb) = match nd.op {
            Op::Input => (z[nd.p as usize], 0.0, 0.0),
            Op::Const => (
                consts.get(nd.p as usize).copied().unwrap_or(f64::NAN),
                0.0,
                0.0,
            ),
            op => {
                let a = vals[nd.a as usize];
                let b = if nd.b == u32::MAX {
                    0.0
                } else {
                    vals[nd.b as usize]
                };
                partials(op, nd.p, a, b)
            }
        };
        vals[k] = v;
        parts[k] = [pa, pb];
    }
}

crate::dispatch::avx2_dispatch! {
    /// One chunk's forward pass: seeds, then every step in order. Compiled a second time for
    /// AVX2 and chosen at run time where the processor has it: the same arithmetic (no
    /// contraction into fused multiply-adds, so bit-identical results) in two 256-bit registers
    /// instead of four 128-bit ones. AVX-512 (one register) measured slower on this machine's
    /// Xeon: the core's clock drops under 512-bit work and takes the rest of the call with it.
    #[inline(never)]
    fn forward_pass[](chunk: &Chunk, parts: &[[f64; 2]], d: &mut [[f64; LANES]])
    where [] => forward_pass_body;
}

#[inline(always)]
fn forward_pass_body(chunk: &Chunk, parts: &[[f64; 2]], d: &mut [[f64; LANES]]) {
    // The steps' indices were checked against these bounds when the chunk was built
    // (`Chunk::check`); checking the two lengths here makes every index below in bounds.
    assert!(d.len() >= chunk.slots && parts.len() >= chunk.nodes);
    d[0] = [0.0; LANES];
    for &(s, l) in &chunk.seeds {
        let mut e = [0.0; LANES];
        e[l as usize] = 1.0;
        d[s as usize] = e;
    }
    for st in &chunk.steps {
        // SAFETY: `st.a`, `st.b`, `st.dst` < `chunk.slots` ≤ `d.len()` and `st.node` <
        // `chunk.nodes` ≤ `parts.len()` (checked at build and above). This loop is the
        // tape's hot path; the four bounds checks were a third of its instructions.
        unsafe {
            let [pa, pb] = *parts.get_unchecked(st.node as usize);
            let da = *d.get_unchecked(st.a as usize);
            let db = *d.get_unchecked(st.b as usize);
            let mut r = [0.0; LANES];
            for l in 0..LANES {
                r[l] = pa * da[l] + pb * db[l];
            }
            *d.get_unchecked_mut(st.dst as usize) = r;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ad;
    use nalgebra::{vector, Matrix3, Vector3};

    struct Mixed;
    impl XuFunction<3, 2> for Mixed {
        type Output<S: Scalar> = SVector<S, 4>;
        fn eval<S: Scalar>(&self, x: &SVector<S, 3>, u: &SVector<S, 2>) -> SVector<S, 4> {
            let r = Matrix3::new(
                x[0].cos(),
                -x[0].sin(),
                S::c(0.0),
                x[0].sin(),
                x[0].cos(),
                S::c(0.0),
                S::c(0.0),
                S::c(0.0),
                S::c(1.0),
            );
            let v = r * Vector3::new(u[0], u[1], x[2]) * S::c(2.0);
            SVector::from([
                v[0] + x[1].powi(3),
                v[1] / (x[2] * x[2] + 1.0),
                x[1].atan2(x[2]) + (u[0] * u[1]).sqrt(),
                S::c(3.0),
            ])
        }
    }

    /// Values and Jacobian rows from the tape, then from dual numbers.
    type ValuesAndJacobians = (Vec<f64>, Vec<Vec<f64>>, Vec<f64>, Vec<Vec<f64>>);

    fn both<F: XuFunction<NX, NU>, const NX: usize, const NU: usize>(
        f: &F,
        cache: &TapeCache,
        x: &SVector<f64, NX>,
        u: &SVector<f64, NU>,
    ) -> ValuesAndJacobians {
        let n = NX + NU;
        let mut v1 = vec![f64::NAN; 64];
        let mut j1 = vec![vec![f64::NAN; n]; 64];
        let (c1, _) =
            jacobian(cache, f, x, u, |i, v| v1[i] = v, |i, j, d| j1[i][j] = d).expect("taped");
        let mut v2 = vec![f64::NAN; 64];
        let mut j2 = vec![vec![f64::NAN; n]; 64];
        let (c2, _) =
            ad::jacobian::<F, NX, NU, 3>(f, x, u, |i, v| v2[i] = v, |i, j, d| j2[i][j] = d);
        assert_eq!(c1, c2);
        v1.truncate(c1);
        j1.truncate(c1);
        v2.truncate(c2);
        j2.truncate(c2);
        (v1, j1, v2, j2)
    }

    fn assert_close(a: &[Vec<f64>], b: &[Vec<f64>], tol: f64) {
        for (ra, rb) in a.iter().zip(b) {
            for (x, y) in ra.iter().zip(rb) {
                assert!((x - y).abs() <= tol * (1.0 + y.abs()), "{x} vs {y}");
            }
        }
    }

    #[test]
    fn taped_jacobian_matches_dual_numbers() {
        let cache = TapeCache::new();
        for k in 0..5 {
            let s = k as f64 * 0.3;
            let (x, u) = (vector![0.3 + s, -0.7, 1.1 - s], vector![0.4 + s, 2.0]);
            let (v1, j1, v2, j2) = both(&Mixed, &cache, &x, &u);
            assert_close(&[v1], &[v2], 1e-15);
            assert_close(&j1, &j2, 1e-14);
        }
        assert_eq!(cache.variants(), 1);
        let tape = cache.tapes().next().unwrap();
        // The constant output and cos/sin of x[0] share nothing with u: fewer steps than a
        // dense 5-variable pass.
        assert!(tape.steps() > 0 && !tape.is_empty());
    }

    /// Constants that change between calls (here through the function's own parameter) are
    /// captured on every call, not frozen at recording.
    struct Param(f64);
    impl XuFunction<2, 1> for Param {
        type Output<S: Scalar> = SVector<S, 2>;
        fn eval<S: Scalar>(&self, x: &SVector<S, 2>, u: &SVector<S, 1>) -> SVector<S, 2> {
            let c = (self.0 * 3.0).sin();
            SVector::from([x[0] * c + u[0] * self.0, (x[1] * self.0).exp()])
        }
    }

    #[test]
    fn changing_constants_are_captured() {
        let cache = TapeCache::new();
        let (x, u) = (vector![0.2, -0.4], vector![1.5]);
        for p in [0.5, 1.5, -2.0] {
            let (v1, j1, v2, j2) = both(&Param(p), &cache, &x, &u);
            assert_close(&[v1], &[v2], 1e-15);
            assert_close(&j1, &j2, 1e-14);
        }
        assert_eq!(cache.variants(), 1);
    }

    /// A function that branches on a traced value: each side gets its own tape.
    struct Branch;
    impl XuFunction<2, 0> for Branch {
        type Output<S: Scalar> = SVector<S, 1>;
        fn eval<S: Scalar>(&self, x: &SVector<S, 2>, _u: &SVector<S, 0>) -> SVector<S, 1> {
            if x[0] > x[1] {
                SVector::from([x[0] * x[0] * x[1]])
            } else {
                SVector::from([x[1].sin() + x[0]])
            }
        }
    }

    #[test]
    fn branching_on_a_traced_value_records_each_side() {
        let cache = TapeCache::new();
        let u = SVector::<f64, 0>::zeros();
        for x in [
            vector![1.0, 0.5],
            vector![0.1, 0.5],
            vector![2.0, -1.0],
            vector![0.0, 3.0],
        ] {
            let (v1, j1, v2, j2) = both(&Branch, &cache, &x, &u);
            assert_close(&[v1], &[v2], 1e-15);
            assert_close(&j1, &j2, 1e-15);
        }
        assert_eq!(cache.variants(), 2);
    }

    /// A long chain of operations needs a handful of derivative slots, not one per node: a
    /// slot is reused once its last reader has run.
    struct Chain;
    impl XuFunction<9, 0> for Chain {
        type Output<S: Scalar> = SVector<S, 1>;
        fn eval<S: Scalar>(&self, x: &SVector<S, 9>, _u: &SVector<S, 0>) -> SVector<S, 1> {
            let mut y = x[0];
            for k in 0..200 {
                y = (y * x[k % 9]).sin() + x[(k + 4) % 9];
            }
            SVector::from([y])
        }
    }

    #[test]
    fn forward_slots_are_reused() {
        let cache = TapeCache::new();
        let x = SVector::<f64, 9>::from_fn(|i, _| 0.1 * i as f64 - 0.3);
        let (v1, j1, v2, j2) = both(&Chain, &cache, &x, &SVector::zeros());
        assert_close(&[v1], &[v2], 1e-15);
        assert_close(&j1, &j2, 1e-12);
        let tape = cache.tapes().next().unwrap();
        assert!(tape.len() > 600, "{} nodes", tape.len());
        // 9 seeds, the zero slot and a few in flight.
        assert!(tape.slots() <= 16, "{} slots", tape.slots());
    }

    /// More structures than the cache holds: the caller is told to use dual numbers.
    struct Many;
    impl XuFunction<1, 0> for Many {
        type Output<S: Scalar> = SVector<S, 1>;
        fn eval<S: Scalar>(&self, x: &SVector<S, 1>, _u: &SVector<S, 0>) -> SVector<S, 1> {
            let n = (x[0].value() * 10.0) as i32;
            SVector::from([x[0].powi(n)])
        }
    }

    #[test]
    fn too_many_structures_fall_back() {
        let cache = TapeCache::new();
        let u = SVector::<f64, 0>::zeros();
        let mut fell_back = 0;
        for k in 0..(MAX_VARIANTS + 5) {
            let x = vector![1.0 + k as f64 * 0.1];
            let mut d = f64::NAN;
            match jacobian(&cache, &Many, &x, &u, |_, _| {}, |_, _, v| d = v) {
                Some(_) => {
                    let n = (x[0] * 10.0) as i32;
                    let exact = n as f64 * x[0].powi(n - 1);
                    assert!((d - exact).abs() < 1e-12 * exact.abs());
                }
                None => fell_back += 1,
            }
        }
        assert_eq!(cache.variants(), MAX_VARIANTS);
        assert_eq!(fell_back, 5);
    }
}
