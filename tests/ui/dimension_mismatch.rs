use ocs::{nalgebra::SVector, Mode, Scalar};

struct Sys;

#[ocs::system(states = 2, inputs = 1)]
impl Sys {
    #[flow]
    fn flow<S: Scalar>(&self, _m: Mode, _t: f64, x: &SVector<S, 3>, _u: &SVector<S, 1>) -> SVector<S, 3> {
        *x
    }
    #[running_cost]
    fn cost<S: Scalar>(&self, _m: Mode, _t: f64, _x: &SVector<S, 2>, u: &SVector<S, 1>) -> S {
        u[0] * u[0]
    }
}

fn main() {}
