//! The `#[system]` attribute macro of ocs.
//!
//! It reads an `impl` block of scalar-generic model functions, keeps them as written, and
//! generates `impl SwitchedSystem<NX, NU>`: `f64` evaluation and exact derivatives by
//! forward-mode dual numbers (see `ocs_core::ad`), taken over a recorded tape of the function
//! when it has more than 8 variables (see `ocs_core::trace`). See `ocs_core::SwitchedSystem` and the
//! `custom_system` example for the user-facing documentation.

mod expand;

use proc_macro::TokenStream;

/// Turns an `impl` block of scalar-generic model functions into a `SwitchedSystem`.
///
/// ```text
/// #[ocs::system(states = 4, inputs = 1)]          // optional: chunk = W, tape = true/false
/// impl MyModel {
///     #[flow]                  fn f<S: Scalar>(&self, mode: Mode, t: f64, x: &SVector<S, 4>, u: &SVector<S, 1>) -> SVector<S, 4>
///     #[running_cost]          fn l<S: Scalar>(&self, mode, t, x, u) -> S
///     #[running_cost(least_squares)]  … -> SVector<S, M>     // L = ½‖r‖², Gauss-Newton Hessian
///     #[terminal_cost]         fn phi<S: Scalar>(&self, mode: Mode, t: f64, x: &SVector<S, 4>) -> S   // or (least_squares)
///     #[state_input_equality]  fn g1<S: Scalar>(&self, mode, t, x, u) -> ConstraintVec<S, CAP>  // or SVector<S, N>
///     #[state_equality]        fn g2<S: Scalar>(&self, mode, t, x) -> ConstraintVec<S, CAP>
///     #[inequality]            fn h<S: Scalar>(&self, mode, t, x, u) -> ConstraintVec<S, CAP>   // h ≥ 0
/// }
/// ```
/// `#[flow]` and `#[running_cost]` are required, the others optional, each at most once.
#[proc_macro_attribute]
pub fn system(attr: TokenStream, item: TokenStream) -> TokenStream {
    expand::expand(attr.into(), item.into())
        .unwrap_or_else(syn::Error::into_compile_error)
        .into()
}
