//! parse → check → generate for `#[system]`.

use proc_macro2::{Span, TokenStream};
use quote::{format_ident, quote, quote_spanned, ToTokens};
use syn::punctuated::Punctuated;
use syn::spanned::Spanned;
use syn::visit_mut::VisitMut;
use syn::{
    Error, Expr, FnArg, GenericArgument, GenericParam, ImplItem, ImplItemFn, ItemImpl, Lit,
    MetaNameValue, PathArguments, ReturnType, Token, Type,
};

/// `states = …, inputs = …, chunk = …`.
struct Args {
    states: Expr,
    inputs: Expr,
    chunk: Option<Expr>,
    tape: Option<Expr>,
}

fn parse_args(attr: TokenStream) -> syn::Result<Args> {
    let metas = syn::parse::Parser::parse2(
        Punctuated::<MetaNameValue, Token![,]>::parse_terminated,
        attr.clone(),
    )?;
    let (mut states, mut inputs, mut chunk, mut tape) = (None, None, None, None);
    for m in metas {
        let name = m
            .path
            .get_ident()
            .map(|i| i.to_string())
            .unwrap_or_default();
        let slot = match name.as_str() {
            "states" => &mut states,
            "inputs" => &mut inputs,
            "chunk" => &mut chunk,
            "tape" => &mut tape,
            _ => {
                return Err(Error::new_spanned(
                    &m.path,
                    "unknown argument: expected `states = NX`, `inputs = NU`, `chunk = W` or `tape = true|false`",
                ))
            }
        };
        if slot.is_some() {
            return Err(Error::new_spanned(&m.path, format!("`{name}` given twice")));
        }
        *slot = Some(m.value);
    }
    let missing = |what: &str| {
        Error::new(
            Span::call_site(),
            format!("missing `{what}`: write `#[system(states = NX, inputs = NU)]`"),
        )
    };
    Ok(Args {
        states: states.ok_or_else(|| missing("states"))?,
        inputs: inputs.ok_or_else(|| missing("inputs"))?,
        chunk,
        tape,
    })
}

#[derive(Clone, Copy, PartialEq, Eq, Debug)]
enum Kind {
    Flow,
    RunningCost { least_squares: bool },
    TerminalCost { least_squares: bool },
    StateInputEquality,
    StateEquality,
    Inequality,
}

impl Kind {
    fn attr_name(self) -> &'static str {
        match self {
            Kind::Flow => "flow",
            Kind::RunningCost { .. } => "running_cost",
            Kind::TerminalCost { .. } => "terminal_cost",
            Kind::StateInputEquality => "state_input_equality",
            Kind::StateEquality => "state_equality",
            Kind::Inequality => "inequality",
        }
    }

    /// Whether the function takes the input `u`.
    fn takes_input(self) -> bool {
        !matches!(self, Kind::TerminalCost { .. } | Kind::StateEquality)
    }

    fn slot(self) -> usize {
        match self {
            Kind::Flow => 0,
            Kind::RunningCost { .. } => 1,
            Kind::TerminalCost { .. } => 2,
            Kind::StateInputEquality => 3,
            Kind::StateEquality => 4,
            Kind::Inequality => 5,
        }
    }
}

const KIND_NAMES: [&str; 6] = [
    "flow",
    "running_cost",
    "terminal_cost",
    "state_input_equality",
    "state_equality",
    "inequality",
];

/// One checked model function.
struct ModelFn {
    kind: Kind,
    ident: syn::Ident,
    /// Return type with the user's scalar replaced by `__S`.
    ret_generic: Type,
    /// Return type with the scalar replaced by `f64`.
    ret_f64: Type,
    /// Second generic argument of the returned vector (its length or capacity), if any.
    len: Option<TokenStream>,
}

/// Reads our attribute off a method, if it has one, and removes it.
fn take_kind(f: &mut ImplItemFn) -> syn::Result<Option<Kind>> {
    let mut found: Option<(Kind, Span)> = None;
    let mut err = None;
    f.attrs.retain(|a| {
        let Some(name) = a.path().get_ident().map(|i| i.to_string()) else {
            return true;
        };
        if !KIND_NAMES.contains(&name.as_str()) {
            return true;
        }
        let least_squares = match &a.meta {
            syn::Meta::Path(_) => false,
            syn::Meta::List(l) if name.ends_with("_cost") => {
                match syn::parse2::<syn::Ident>(l.tokens.clone()) {
                    Ok(i) if i == "least_squares" => true,
                    _ => {
                        err.get_or_insert(Error::new_spanned(
                            &l.tokens,
                            format!("expected `#[{name}]` or `#[{name}(least_squares)]`"),
                        ));
                        false
                    }
                }
            }
            other => {
                err.get_or_insert(Error::new_spanned(
                    other,
                    format!("`#[{name}]` takes no arguments"),
                ));
                false
            }
        };
        let kind = match name.as_str() {
            "flow" => Kind::Flow,
            "running_cost" => Kind::RunningCost { least_squares },
            "terminal_cost" => Kind::TerminalCost { least_squares },
            "state_input_equality" => Kind::StateInputEquality,
            "state_equality" => Kind::StateEquality,
            _ => Kind::Inequality,
        };
        if let Some((prev, _)) = found {
            err.get_or_insert(Error::new_spanned(
                a,
                format!(
                    "a function can have one role only; it is already `#[{}]`",
                    prev.attr_name()
                ),
            ));
        }
        found = Some((kind, a.span()));
        false
    });
    match err {
        Some(e) => Err(e),
        None => Ok(found.map(|(k, _)| k)),
    }
}

fn int_literal(tokens: &TokenStream) -> Option<u64> {
    match syn::parse2::<Expr>(tokens.clone()).ok()? {
        Expr::Lit(l) => match l.lit {
            Lit::Int(i) => i.base10_parse().ok(),
            _ => None,
        },
        _ => None,
    }
}

/// If `ty` is `Name<scalar, N>` (last path segment `Name`), returns `N`'s tokens.
fn vector_len(ty: &Type, names: &[&str], scalar: &syn::Ident) -> Option<TokenStream> {
    let Type::Path(p) = ty else { return None };
    let seg = p.path.segments.last()?;
    if !names.iter().any(|n| seg.ident == n) {
        return None;
    }
    let PathArguments::AngleBracketed(args) = &seg.arguments else {
        return None;
    };
    if args.args.len() != 2 {
        return None;
    }
    match &args.args[0] {
        GenericArgument::Type(Type::Path(s)) if s.path.is_ident(scalar) => {}
        _ => return None,
    }
    Some(match &args.args[1] {
        GenericArgument::Const(e) => e.to_token_stream(),
        GenericArgument::Type(t) => t.to_token_stream(),
        _ => return None,
    })
}

fn is_scalar(ty: &Type, scalar: &syn::Ident) -> bool {
    matches!(ty, Type::Path(p) if p.path.is_ident(scalar))
}

/// Replaces the user's scalar type parameter by another type in a signature type.
struct Rename<'a> {
    from: &'a syn::Ident,
    to: Type,
}

impl VisitMut for Rename<'_> {
    fn visit_type_mut(&mut self, ty: &mut Type) {
        if is_scalar(ty, self.from) {
            *ty = self.to.clone();
        } else {
            syn::visit_mut::visit_type_mut(self, ty);
        }
    }
}

fn renamed(ty: &Type, from: &syn::Ident, to: Type) -> Type {
    let mut ty = ty.clone();
    Rename { from, to }.visit_type_mut(&mut ty);
    ty
}

fn check_fn(f: &ImplItemFn, kind: Kind, args: &Args) -> syn::Result<ModelFn> {
    let name = kind.attr_name();
    let sig = &f.sig;
    let expected = if kind.takes_input() {
        "(&self, mode: Mode, t: f64, x: &SVector<S, NX>, u: &SVector<S, NU>)"
    } else {
        "(&self, mode: Mode, t: f64, x: &SVector<S, NX>)"
    };
    // Exactly one type parameter: the scalar.
    let types: Vec<_> = sig
        .generics
        .params
        .iter()
        .filter_map(|p| match p {
            GenericParam::Type(t) => Some(t),
            _ => None,
        })
        .collect();
    let consts = sig
        .generics
        .params
        .iter()
        .any(|p| matches!(p, GenericParam::Const(_)));
    if types.len() != 1 || consts {
        return Err(Error::new_spanned(
            if sig.generics.params.is_empty() {
                sig.ident.to_token_stream()
            } else {
                sig.generics.to_token_stream()
            },
            format!(
                "a `#[{name}]` function must be generic over exactly one scalar type, \
                 e.g. `fn {}<S: Scalar>{expected}`",
                sig.ident
            ),
        ));
    }
    let scalar = &types[0].ident;
    let mut inputs = sig.inputs.iter();
    match inputs.next() {
        Some(FnArg::Receiver(r)) if r.reference.is_some() && r.mutability.is_none() => {}
        _ => {
            return Err(Error::new_spanned(
                &sig.inputs,
                format!("a `#[{name}]` function takes `&self` first: expected `{expected}`"),
            ))
        }
    }
    let typed: Vec<&syn::PatType> = inputs
        .filter_map(|a| match a {
            FnArg::Typed(t) => Some(t),
            FnArg::Receiver(_) => None,
        })
        .collect();
    let want = if kind.takes_input() { 4 } else { 3 };
    if typed.len() != want {
        return Err(Error::new_spanned(
            &sig.inputs,
            format!(
                "a `#[{name}]` function takes {want} arguments after `&self`: expected `{expected}`"
            ),
        ));
    }
    let is_path = |ty: &Type, last: &str| matches!(ty, Type::Path(p) if p.path.segments.last().is_some_and(|s| s.ident == last));
    if !is_path(&typed[0].ty, "Mode") {
        return Err(Error::new_spanned(
            &typed[0].ty,
            format!("argument 1 of a `#[{name}]` function is the mode: expected `{expected}`"),
        ));
    }
    if !is_path(&typed[1].ty, "f64") {
        return Err(Error::new_spanned(
            &typed[1].ty,
            format!(
                "argument 2 of a `#[{name}]` function is the time `t: f64`: expected `{expected}`"
            ),
        ));
    }
    let check_vec = |pat: &syn::PatType,
                     what: &str,
                     dim: &Expr,
                     dim_name: &str|
     -> syn::Result<()> {
        let len = match &*pat.ty {
            Type::Reference(r) if r.mutability.is_none() => {
                vector_len(&r.elem, &["SVector"], scalar)
            }
            _ => None,
        };
        let Some(len) = len else {
            return Err(Error::new_spanned(
                &pat.ty,
                format!(
                    "the {what} of a `#[{name}]` function is `&SVector<{scalar}, {dim_name}>`: expected `{expected}`"
                ),
            ));
        };
        if let (Some(a), Some(b)) = (int_literal(&len), int_literal(&dim.to_token_stream())) {
            if a != b {
                return Err(Error::new_spanned(
                    &pat.ty,
                    format!("the {what} has {a} entries but the system declares {dim_name} = {b}"),
                ));
            }
        }
        Ok(())
    };
    check_vec(typed[2], "state x", &args.states, "states")?;
    if kind.takes_input() {
        check_vec(typed[3], "input u", &args.inputs, "inputs")?;
    }
    let ReturnType::Type(_, ret) = &sig.output else {
        return Err(Error::new_spanned(
            &sig.ident,
            format!(
                "a `#[{name}]` function returns a value: {}",
                return_hint(kind, scalar)
            ),
        ));
    };
    let len = match kind {
        Kind::RunningCost {
            least_squares: false,
        }
        | Kind::TerminalCost {
            least_squares: false,
        } => {
            if !is_scalar(ret, scalar) {
                return Err(Error::new_spanned(ret, return_hint(kind, scalar)));
            }
            None
        }
        Kind::Flow | Kind::RunningCost { .. } | Kind::TerminalCost { .. } => {
            let Some(len) = vector_len(ret, &["SVector"], scalar) else {
                return Err(Error::new_spanned(ret, return_hint(kind, scalar)));
            };
            if kind == Kind::Flow {
                if let (Some(a), Some(b)) = (
                    int_literal(&len),
                    int_literal(&args.states.to_token_stream()),
                ) {
                    if a != b {
                        return Err(Error::new_spanned(
                            ret,
                            format!("the flow map returns {a} entries but the system declares states = {b}"),
                        ));
                    }
                }
            }
            Some(len)
        }
        Kind::StateInputEquality | Kind::StateEquality | Kind::Inequality => {
            let Some(len) = vector_len(ret, &["SVector", "ConstraintVec"], scalar) else {
                return Err(Error::new_spanned(ret, return_hint(kind, scalar)));
            };
            Some(len)
        }
    };
    let under_s: Type = syn::parse_quote!(__S);
    Ok(ModelFn {
        kind,
        ident: sig.ident.clone(),
        ret_generic: renamed(ret, scalar, under_s),
        ret_f64: renamed(ret, scalar, syn::parse_quote!(f64)),
        len,
    })
}

fn return_hint(kind: Kind, s: &syn::Ident) -> String {
    match kind {
        Kind::Flow => format!("a `#[flow]` function returns ẋ: `SVector<{s}, NX>`"),
        Kind::RunningCost { least_squares: false } | Kind::TerminalCost { least_squares: false } => {
            format!(
                "a `#[{}]` function returns the cost `{s}` (or, with `(least_squares)`, a residual `SVector<{s}, M>`)",
                kind.attr_name()
            )
        }
        Kind::RunningCost { .. } | Kind::TerminalCost { .. } => format!(
            "a `#[{}(least_squares)]` function returns the residual `r` of `½‖r‖²` as `SVector<{s}, M>`",
            kind.attr_name()
        ),
        _ => format!(
            "a `#[{}]` function returns `SVector<{s}, N>` or `ConstraintVec<{s}, CAPACITY>`",
            kind.attr_name()
        ),
    }
}

/// Path of ocs-core as the calling crate sees it.
fn core_path() -> TokenStream {
    use proc_macro_crate::{crate_name, FoundCrate};
    match crate_name("ocs-core") {
        Ok(FoundCrate::Itself) => quote!(crate),
        Ok(FoundCrate::Name(n)) => {
            let i = format_ident!("{}", n);
            quote!(::#i)
        }
        Err(_) => match crate_name("ocs") {
            Ok(FoundCrate::Name(n)) => {
                let i = format_ident!("{}", n);
                quote!(::#i::core)
            }
            _ => quote!(::ocs::core),
        },
    }
}

pub fn expand(attr: TokenStream, item: TokenStream) -> syn::Result<TokenStream> {
    let mut imp: ItemImpl = syn::parse2(item).map_err(|e| {
        Error::new(
            e.span(),
            "`#[system]` goes on an `impl MyModel { … }` block of model functions",
        )
    })?;
    let args = match parse_args(attr) {
        Ok(a) => a,
        Err(e) => {
            for item in imp.items.iter_mut() {
                if let ImplItem::Fn(f) = item {
                    let _ = take_kind(f);
                }
            }
            let e = e.into_compile_error();
            return Ok(quote! { #imp #e });
        }
    };
    if let Some((_, path, _)) = &imp.trait_ {
        return Err(Error::new_spanned(
            path,
            "`#[system]` goes on an inherent `impl MyModel { … }` block, not a trait impl",
        ));
    }
    let mut fns: [Option<ModelFn>; 6] = Default::default();
    let mut errors: Option<Error> = None;
    for item in imp.items.iter_mut() {
        let ImplItem::Fn(f) = item else { continue };
        let kind = match take_kind(f) {
            Ok(Some(k)) => k,
            Ok(None) => continue,
            Err(e) => {
                combine(&mut errors, e);
                continue;
            }
        };
        match check_fn(f, kind, &args) {
            Ok(m) => {
                let slot = &mut fns[kind.slot()];
                if slot.is_some() {
                    combine(
                        &mut errors,
                        Error::new_spanned(
                            &f.sig.ident,
                            format!("only one `#[{}]` function is allowed", kind.attr_name()),
                        ),
                    );
                } else {
                    *slot = Some(m);
                }
            }
            Err(e) => combine(&mut errors, e),
        }
    }
    let [flow, running, terminal, g1, g2, ineq] = fns;
    if flow.is_none() {
        combine(
            &mut errors,
            Error::new_spanned(
                &imp.self_ty,
                "a system needs a `#[flow]` function (ẋ = f(x, u))",
            ),
        );
    }
    if running.is_none() {
        combine(
            &mut errors,
            Error::new_spanned(&imp.self_ty, "a system needs a `#[running_cost]` function"),
        );
    }
    // On error keep the user's impl (minus our attributes) so that the only diagnostics are
    // ours, not a cascade of "unused" or "not found" ones.
    let (Some(flow), Some(running), None) = (flow, running, &errors) else {
        let e = errors.map(Error::into_compile_error);
        return Ok(quote! { #imp #e });
    };
    let generated = generate(
        &args,
        &imp,
        &flow,
        &running,
        terminal.as_ref(),
        g1.as_ref(),
        g2.as_ref(),
        ineq.as_ref(),
    );
    Ok(quote! {
        #imp
        #generated
    })
}

fn combine(acc: &mut Option<Error>, e: Error) {
    match acc {
        Some(a) => a.combine(e),
        None => *acc = Some(e),
    }
}

/// The adapter struct wrapping one model function as an `XuFunction`.
fn adapter(
    core: &TokenStream,
    imp: &ItemImpl,
    f: &ModelFn,
    n: &TokenStream,
) -> (syn::Ident, TokenStream) {
    let name = format_ident!("__Ocs_{}", f.ident);
    let (_, _, where_c) = imp.generics.split_for_impl();
    let self_ty = &imp.self_ty;
    let ident = &f.ident;
    let ret = &f.ret_generic;
    let (nu, call) = if f.kind.takes_input() {
        (
            quote!(__NU),
            quote!(<#self_ty>::#ident::<__S>(self.0, self.1, self.2, x, u)),
        )
    } else {
        (
            quote!(0),
            quote!({ let _ = u; <#self_ty>::#ident::<__S>(self.0, self.1, self.2, x) }),
        )
    };
    let _ = n;
    let mut generics = imp.generics.clone();
    generics.params.insert(0, syn::parse_quote!('__a));
    let (impl_params, _, _) = generics.split_for_impl();
    let def = quote! {
        #[allow(non_camel_case_types)]
        struct #name<'__a, __T: ?Sized>(&'__a __T, #core::Mode, f64);
        impl #impl_params #core::ad::XuFunction<__NX, #nu> for #name<'__a, #self_ty> #where_c {
            type Output<__S: #core::Scalar> = #ret;
            #[inline(always)]
            fn eval<__S: #core::Scalar>(
                &self,
                x: &#core::__private::nalgebra::SVector<__S, __NX>,
                u: &#core::__private::nalgebra::SVector<__S, #nu>,
            ) -> Self::Output<__S> {
                #call
            }
        }
    };
    (name, def)
}

#[allow(clippy::too_many_arguments)]
fn generate(
    args: &Args,
    imp: &ItemImpl,
    flow: &ModelFn,
    running: &ModelFn,
    terminal: Option<&ModelFn>,
    g1: Option<&ModelFn>,
    g2: Option<&ModelFn>,
    ineq: Option<&ModelFn>,
) -> TokenStream {
    let core = core_path();
    let na = quote!(#core::__private::nalgebra);
    let states = &args.states;
    let inputs = &args.inputs;
    let chunk = match &args.chunk {
        Some(c) => quote!(#c),
        None => quote!(#core::ad::chunk_width(__NX + __NU)),
    };
    let chunk_x = match &args.chunk {
        Some(c) => quote!(#c),
        None => quote!(#core::ad::chunk_width(__NX)),
    };
    let (tape, tape_x) = match &args.tape {
        Some(t) => (quote!(#t), quote!(#t)),
        None => (
            quote!(#core::ad::use_tape(__NX + __NU)),
            quote!(#core::ad::use_tape(__NX)),
        ),
    };
    // Each use site gets its own cache of tapes: a `static` in a block.
    let tapes = quote!({
        static __TAPES: #core::trace::TapeCache = #core::trace::TapeCache::new();
        if __TAPE { ::core::option::Option::Some(&__TAPES) } else { ::core::option::Option::None }
    });
    let tapes_x = quote!({
        static __TAPES: #core::trace::TapeCache = #core::trace::TapeCache::new();
        if __TAPE_X { ::core::option::Option::Some(&__TAPES) } else { ::core::option::Option::None }
    });
    let self_ty = &imp.self_ty;
    let (impl_g, _, where_c) = imp.generics.split_for_impl();
    let empty = quote!();
    let mut defs = Vec::new();
    let mut add = |f: &ModelFn| {
        let (name, def) = adapter(&core, imp, f, &empty);
        defs.push(def);
        name
    };

    let sv = |n: TokenStream| quote!(#na::SVector<f64, #n>);
    let x_ty = sv(quote!(__NX));
    let u_ty = sv(quote!(__NU));

    // --- flow
    let flow_ident = &flow.ident;
    let flow_ad = add(flow);
    let (_, _, where_c2) = imp.generics.split_for_impl();
    let mut generics2 = imp.generics.clone();
    generics2.params.insert(0, syn::parse_quote!('__a));
    let (impl_params2, _, _) = generics2.split_for_impl();
    let costate_def = quote! {
        #[allow(non_camel_case_types)]
        struct __Ocs_costate_flow<'__a, __T: ?Sized>(&'__a __T, #core::Mode, f64, &'__a #na::SVector<f64, __NX>);
        impl #impl_params2 #core::ad::XuFunction<__NX, __NU> for __Ocs_costate_flow<'__a, #self_ty> #where_c2 {
            type Output<__S: #core::Scalar> = __S;
            #[inline(always)]
            fn eval<__S: #core::Scalar>(
                &self,
                x: &#na::SVector<__S, __NX>,
                u: &#na::SVector<__S, __NU>,
            ) -> __S {
                let f = <#self_ty>::#flow_ident::<__S>(self.0, self.1, self.2, x, u);
                let mut acc = __S::from(0.0);
                for i in 0..__NX {
                    acc += f[i] * self.3[i];
                }
                acc
            }
        }
    };
    let flow_methods = quote! {
        #[inline]
        fn flow_costate_quadratic(&self, mode: #core::Mode, t: f64, x: &#x_ty, u: &#u_ty, costate: &#x_ty, out: &mut #core::CostQuadratic<__NX, __NU>) -> bool {
            #core::ad::quadratic_into::<_, __NX, __NU, __W>(&__Ocs_costate_flow(self, mode, t, costate), x, u, out);
            true
        }
        #[inline]
        fn flow(&self, mode: #core::Mode, t: f64, x: &#x_ty, u: &#u_ty) -> #x_ty {
            <#self_ty>::#flow_ident::<f64>(self, mode, t, x, u)
        }
        #[inline]
        fn flow_linear(&self, mode: #core::Mode, t: f64, x: &#x_ty, u: &#u_ty, out: &mut #core::FlowLinear<__NX, __NU>) {
            let #core::FlowLinear { value, a, b } = out;
            #core::ad::jacobian_with::<_, __NX, __NU, __W>(#tapes,
                &#flow_ad(self, mode, t), x, u,
                |i, v| value[i] = v,
                |i, j, v| if j < __NX { a[(i, j)] = v } else { b[(i, j - __NX)] = v },
            );
        }
    };

    // --- running cost
    let rc_ident = &running.ident;
    let rc_ad = add(running);
    let mut exact_hessian = true;
    let running_methods = match running.kind {
        Kind::RunningCost {
            least_squares: true,
        } => {
            exact_hessian = false;
            let m = running.len.clone().unwrap_or_default();
            quote! {
                #[inline]
                fn running_cost(&self, mode: #core::Mode, t: f64, x: &#x_ty, u: &#u_ty) -> f64 {
                    let r = <#self_ty>::#rc_ident::<f64>(self, mode, t, x, u);
                    r.norm_squared() * 0.5
                }
                #[inline]
                fn running_cost_quadratic(&self, mode: #core::Mode, t: f64, x: &#x_ty, u: &#u_ty, out: &mut #core::CostQuadratic<__NX, __NU>) {
                    const __M: usize = #m;
                    let mut jx = #na::SMatrix::<f64, __M, __NX>::zeros();
                    let mut ju = #na::SMatrix::<f64, __M, __NU>::zeros();
                    let mut r = #na::SVector::<f64, __M>::zeros();
                    #core::ad::residual_jacobian_with::<_, __NX, __NU, __M, __W>(#tapes,&#rc_ad(self, mode, t), x, u, &mut jx, &mut ju, &mut r);
                    #core::ad::gauss_newton_into(&jx, &ju, &r, out);
                }
            }
        }
        _ => quote! {
            #[inline]
            fn running_cost(&self, mode: #core::Mode, t: f64, x: &#x_ty, u: &#u_ty) -> f64 {
                <#self_ty>::#rc_ident::<f64>(self, mode, t, x, u)
            }
            #[inline]
            fn running_cost_quadratic(&self, mode: #core::Mode, t: f64, x: &#x_ty, u: &#u_ty, out: &mut #core::CostQuadratic<__NX, __NU>) {
                #core::ad::quadratic_into::<_, __NX, __NU, __W>(&#rc_ad(self, mode, t), x, u, out);
            }
        },
    };

    // --- terminal cost
    let empty_u = quote!(#na::SVector::<f64, 0>::zeros());
    let terminal_methods = match terminal {
        None => quote!(),
        Some(tc) => {
            let ident = &tc.ident;
            let ad = add(tc);
            match tc.kind {
                Kind::TerminalCost {
                    least_squares: true,
                } => {
                    exact_hessian = false;
                    let m = tc.len.clone().unwrap_or_default();
                    quote! {
                        #[inline]
                        fn terminal_cost(&self, mode: #core::Mode, t: f64, x: &#x_ty) -> f64 {
                            <#self_ty>::#ident::<f64>(self, mode, t, x).norm_squared() * 0.5
                        }
                        #[inline]
                        fn terminal_cost_quadratic(&self, mode: #core::Mode, t: f64, x: &#x_ty, out: &mut #core::TerminalQuadratic<__NX>) {
                            const __M: usize = #m;
                            let mut jx = #na::SMatrix::<f64, __M, __NX>::zeros();
                            let mut ju = #na::SMatrix::<f64, __M, 0>::zeros();
                            let mut r = #na::SVector::<f64, __M>::zeros();
                            #core::ad::residual_jacobian_with::<_, __NX, 0, __M, __WX>(#tapes_x,&#ad(self, mode, t), x, &#empty_u, &mut jx, &mut ju, &mut r);
                            out.value = r.norm_squared() * 0.5;
                            out.dx.gemv_tr(1.0, &jx, &r, 0.0);
                            out.dxx.gemm_tr(1.0, &jx, &jx, 0.0);
                        }
                    }
                }
                _ => quote! {
                    #[inline]
                    fn terminal_cost(&self, mode: #core::Mode, t: f64, x: &#x_ty) -> f64 {
                        <#self_ty>::#ident::<f64>(self, mode, t, x)
                    }
                    #[inline]
                    fn terminal_cost_quadratic(&self, mode: #core::Mode, t: f64, x: &#x_ty, out: &mut #core::TerminalQuadratic<__NX>) {
                        let #core::TerminalQuadratic { value, dx, dxx } = out;
                        *value = #core::ad::hessian::<_, __NX, 0, __WX>(
                            &#ad(self, mode, t), x, &#empty_u,
                            |j, v| dx[j] = v,
                            |i, j, v| dxx[(i, j)] = v,
                        );
                    }
                },
            }
        }
    };

    // --- constraints
    let cap_of = |f: &ModelFn| {
        let ret = &f.ret_f64;
        quote!(<#ret as #core::ConstraintValues<f64>>::CAPACITY)
    };
    let overflow_check =
        |f: &ModelFn, count: TokenStream, overflow: TokenStream, limit: TokenStream| {
            let name = f.ident.to_string();
            quote! {
                if #overflow > 0 || #count > #limit {
                    return Err(#core::ModelError::CapacityExceeded {
                        function: #name,
                        mode,
                        count: #count + #overflow,
                        capacity: #limit,
                    });
                }
            }
        };
    let mut capacity_asserts = Vec::new();
    let (mut cap1, mut cap2, mut cap3) = (quote!(0), quote!(0), quote!(0));
    let g1_methods = match g1 {
        None => quote!(),
        Some(g) => {
            let ident = &g.ident;
            let ad = add(g);
            let cap = cap_of(g);
            cap1 = cap.clone();
            let msg = format!(
                "`{ident}`: a system cannot have more state-input equality constraints than inputs"
            );
            capacity_asserts
                .push(quote_spanned!(g.ident.span()=> const _: () = assert!(#cap <= __NU, #msg);));
            let chk = overflow_check(
                g,
                quote!(n),
                quote!(#core::ConstraintValues::<f64>::overflow(&y)),
                quote!(#cap),
            );
            let chk2 = overflow_check(g, quote!(n), quote!(over), quote!(#cap));
            quote! {
                #[inline]
                fn state_input_equality(&self, mode: #core::Mode, t: f64, x: &#x_ty, u: &#u_ty, out: &mut #u_ty) -> Result<usize, #core::ModelError> {
                    let y = <#self_ty>::#ident::<f64>(self, mode, t, x, u);
                    let n = #core::ConstraintValues::<f64>::count(&y);
                    #chk
                    for i in 0..n { out[i] = #core::ConstraintValues::<f64>::get(&y, i); }
                    Ok(n)
                }
                #[inline]
                fn state_input_equality_linear(&self, mode: #core::Mode, t: f64, x: &#x_ty, u: &#u_ty, out: &mut #core::StateInputEqualityLq<__NX, __NU>) -> Result<(), #core::ModelError> {
                    let #core::StateInputEqualityLq { count, c, d, e } = out;
                    c.fill(0.0); d.fill(0.0); e.fill(0.0);
                    let (n, over) = #core::ad::jacobian_with::<_, __NX, __NU, __W>(#tapes,
                        &#ad(self, mode, t), x, u,
                        |i, v| if i < __NU { e[i] = v },
                        |i, j, v| if i < __NU { if j < __NX { c[(i, j)] = v } else { d[(i, j - __NX)] = v } },
                    );
                    #chk2
                    *count = n;
                    Ok(())
                }
            }
        }
    };
    let g2_methods = match g2 {
        None => quote!(),
        Some(g) => {
            let ident = &g.ident;
            let ad = add(g);
            let cap = cap_of(g);
            cap2 = cap.clone();
            let msg = format!(
                "`{ident}`: a system cannot have more state-only equality constraints than states"
            );
            capacity_asserts
                .push(quote_spanned!(g.ident.span()=> const _: () = assert!(#cap <= __NX, #msg);));
            let chk = overflow_check(
                g,
                quote!(n),
                quote!(#core::ConstraintValues::<f64>::overflow(&y)),
                quote!(#cap),
            );
            let chk2 = overflow_check(g, quote!(n), quote!(over), quote!(#cap));
            quote! {
                #[inline]
                fn state_equality(&self, mode: #core::Mode, t: f64, x: &#x_ty, out: &mut #x_ty) -> Result<usize, #core::ModelError> {
                    let y = <#self_ty>::#ident::<f64>(self, mode, t, x);
                    let n = #core::ConstraintValues::<f64>::count(&y);
                    #chk
                    for i in 0..n { out[i] = #core::ConstraintValues::<f64>::get(&y, i); }
                    Ok(n)
                }
                #[inline]
                fn state_equality_linear(&self, mode: #core::Mode, t: f64, x: &#x_ty, out: &mut #core::StateEqualityLq<__NX>) -> Result<(), #core::ModelError> {
                    let #core::StateEqualityLq { count, f, h } = out;
                    f.fill(0.0); h.fill(0.0);
                    let (n, over) = #core::ad::jacobian_with::<_, __NX, 0, __WX>(#tapes_x,
                        &#ad(self, mode, t), x, &#empty_u,
                        |i, v| if i < __NX { h[i] = v },
                        |i, j, v| if i < __NX { f[(i, j)] = v },
                    );
                    #chk2
                    *count = n;
                    Ok(())
                }
            }
        }
    };
    let ineq_methods = match ineq {
        None => quote!(),
        Some(g) => {
            let ident = &g.ident;
            let ad = add(g);
            let cap = cap_of(g);
            cap3 = cap.clone();
            let chk = overflow_check(
                g,
                quote!(n),
                quote!(#core::ConstraintValues::<f64>::overflow(&y)),
                quote!(out.len().min(#cap)),
            );
            let chk2 = overflow_check(g, quote!(n), quote!(over), quote!(value.len().min(#cap)));
            quote! {
                #[inline]
                fn inequality(&self, mode: #core::Mode, t: f64, x: &#x_ty, u: &#u_ty, out: &mut #na::DVector<f64>) -> Result<usize, #core::ModelError> {
                    let y = <#self_ty>::#ident::<f64>(self, mode, t, x, u);
                    let n = #core::ConstraintValues::<f64>::count(&y);
                    #chk
                    for i in 0..n { out[i] = #core::ConstraintValues::<f64>::get(&y, i); }
                    Ok(n)
                }
                #[inline]
                fn inequality_linear(&self, mode: #core::Mode, t: f64, x: &#x_ty, u: &#u_ty, out: &mut #core::InequalityLq) -> Result<(), #core::ModelError> {
                    let #core::InequalityLq { count, value, dx, du } = out;
                    let rows = value.len();
                    let (n, over) = #core::ad::jacobian_with::<_, __NX, __NU, __W>(#tapes,
                        &#ad(self, mode, t), x, u,
                        |i, v| if i < rows { value[i] = v },
                        |i, j, v| if i < rows { if j < __NX { dx[(i, j)] = v } else { du[(i, j - __NX)] = v } },
                    );
                    #chk2
                    *count = n;
                    Ok(())
                }
            }
        }
    };

    quote! {
        const _: () = {
            const __NX: usize = #states;
            const __NU: usize = #inputs;
            const __W: usize = #chunk;
            #[allow(dead_code)]
            const __WX: usize = #chunk_x;
            #[allow(dead_code)]
            const __TAPE: bool = #tape;
            #[allow(dead_code)]
            const __TAPE_X: bool = #tape_x;
            #(#capacity_asserts)*
            #(#defs)*
            #costate_def
            impl #impl_g #core::SwitchedSystem<__NX, __NU> for #self_ty #where_c {
                fn capacities(&self) -> #core::ConstraintCapacities {
                    #core::ConstraintCapacities { state_input: #cap1, state: #cap2, inequality: #cap3 }
                }
                fn cost_hessian_is_exact(&self) -> bool { #exact_hessian }
                #flow_methods
                #running_methods
                #terminal_methods
                #g1_methods
                #g2_methods
                #ineq_methods
            }
        };
    }
}
