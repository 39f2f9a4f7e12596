use ocs::{nalgebra::SVector, Mode};

struct Sys;

#[ocs::system(states = 2, inputs = 1)]
impl Sys {
    #[flow]
    fn flow(&self, _m: Mode, _t: f64, x: &SVector<f64, 2>, _u: &SVector<f64, 1>) -> SVector<f64, 2> {
        *x
    }
    #[running_cost]
    fn cost<S: ocs::Scalar>(&self, _m: Mode, _t: f64, _x: &SVector<S, 2>, u: &SVector<S, 1>) -> S {
        u[0] * u[0]
    }
}

fn main() {}
