//! HyQ kinematics against Pinocchio, dual-number checks of the analytic derivatives, URDF
//! generality (fixed-joint folding, renamed frames, synthetic robot) and typed errors.
//!
//! Tolerances (all absolute): foot positions, foot Jacobians and CoM ≤ 1e-9; composite inertia
//! and both parts of the centroidal momentum matrix ≤ 1e-8 (entries are at most ~12.6 kg m², so
//! absolute 1e-8 is also ≤ 1e-8 relative to the largest entry); total mass ≤ 1e-12.

use nalgebra::{Matrix3, SMatrix, SVector, Vector3};
use num_dual::DualSVec64;
use ocs_core::Scalar;
use ocs_models::legged::{
    KinematicsError, KinematicsTerms, Leg, LegFrames, QuadrupedKinematics,
    HYQ_STANDING_BASE_HEIGHT, HYQ_STANDING_Q, HYQ_URDF,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde_json::Value;

const REFERENCE: &str = include_str!("../data/hyq/reference.json");

fn vec3(v: &Value) -> Vector3<f64> {
    Vector3::from_fn(|i, _| v[i].as_f64().expect("number"))
}

/// A 3×3 matrix from a list of rows.
fn mat3(v: &Value) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| v[i][j].as_f64().expect("number"))
}

/// A 3×12 matrix from `{lf: rows, rf: rows, lh: rows, rh: rows}`.
fn by_leg(v: &Value) -> SMatrix<f64, 3, 12> {
    let mut m = SMatrix::<f64, 3, 12>::zeros();
    for leg in Leg::ALL {
        m.fixed_view_mut::<3, 3>(0, 3 * leg.index())
            .copy_from(&mat3(&v[leg.name()]));
    }
    m
}

fn max_abs<const R: usize, const C: usize>(a: &SMatrix<f64, R, C>, b: &SMatrix<f64, R, C>) -> f64 {
    (a - b).abs().max()
}

#[derive(Default, Debug)]
struct MaxErrors {
    foot_pos: f64,
    foot_jac: f64,
    com: f64,
    inertia: f64,
    a_angular: f64,
    a_linear: f64,
}

#[test]
fn matches_pinocchio_reference() {
    let reference: Value = serde_json::from_str(REFERENCE).expect("reference.json parses");
    let kin = QuadrupedKinematics::hyq();
    let mass = reference["total_mass"].as_f64().expect("total_mass");
    assert!(
        (kin.total_mass() - mass).abs() <= 1e-12 * mass,
        "total mass {} vs {mass}",
        kin.total_mass()
    );

    let configs = reference["configurations"]
        .as_array()
        .expect("configurations");
    assert!(!configs.is_empty());
    let mut worst = MaxErrors::default();
    for config in configs {
        let name = config["name"].as_str().expect("name");
        let q = SVector::<f64, 12>::from_fn(|i, _| config["q_lf_rf_lh_rh"][i].as_f64().unwrap());
        let t = kin.terms(&q);
        let mut err = MaxErrors::default();
        for leg in Leg::ALL {
            let foot = &config["feet"][leg.name()];
            let l = leg.index();
            err.foot_pos = err
                .foot_pos
                .max(max_abs(&t.feet_pos[l], &vec3(&foot["pos_base"])));
            err.foot_jac = err
                .foot_jac
                .max(max_abs(&t.feet_jac[l], &mat3(&foot["jac_base"])));
        }
        err.com = max_abs(&t.com, &vec3(&config["com_base"]));
        err.inertia = max_abs(
            &t.inertia,
            &mat3(&config["composite_inertia_about_com_base"]),
        );
        err.a_angular = max_abs(&t.a_angular, &by_leg(&config["Ag_angular_joints_by_leg"]));
        err.a_linear = max_abs(&t.a_linear, &by_leg(&config["Ag_linear_joints_by_leg"]));
        println!("{name}: {err:?}");
        assert!(
            err.foot_pos <= 1e-9,
            "{name}: foot position error {}",
            err.foot_pos
        );
        assert!(
            err.foot_jac <= 1e-9,
            "{name}: foot Jacobian error {}",
            err.foot_jac
        );
        assert!(err.com <= 1e-9, "{name}: CoM error {}", err.com);
        assert!(
            err.inertia <= 1e-8,
            "{name}: composite inertia error {}",
            err.inertia
        );
        assert!(
            err.a_angular <= 1e-8,
            "{name}: A_angular error {}",
            err.a_angular
        );
        assert!(
            err.a_linear <= 1e-8,
            "{name}: A_linear error {}",
            err.a_linear
        );
        worst.foot_pos = worst.foot_pos.max(err.foot_pos);
        worst.foot_jac = worst.foot_jac.max(err.foot_jac);
        worst.com = worst.com.max(err.com);
        worst.inertia = worst.inertia.max(err.inertia);
        worst.a_angular = worst.a_angular.max(err.a_angular);
        worst.a_linear = worst.a_linear.max(err.a_linear);
    }
    println!("max over {} configurations: {worst:?}", configs.len());
}

#[test]
fn standing_constants_match_reference() {
    let reference: Value = serde_json::from_str(REFERENCE).unwrap();
    let standing: Vec<f64> = reference["standing_q_lf_rf_lh_rh"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    assert_eq!(standing, HYQ_STANDING_Q);
    let kin = QuadrupedKinematics::hyq();
    for p in kin.feet_positions(&SVector::from(HYQ_STANDING_Q)) {
        assert!(
            (p.z + HYQ_STANDING_BASE_HEIGHT).abs() < 1e-4,
            "foot z {}",
            p.z
        );
    }
}

/// Seeded random configurations inside the joint limits.
fn random_configurations(kin: &QuadrupedKinematics, n: usize) -> Vec<SVector<f64, 12>> {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let (lo, hi) = (kin.lower_limits(), kin.upper_limits());
    (0..n)
        .map(|_| {
            SVector::from_fn(|i, _| {
                let pi = std::f64::consts::PI;
                rng.random_range(lo[i].max(-pi)..hi[i].min(pi))
            })
        })
        .collect()
}

fn seeded<const N: usize>(q: &SVector<f64, 12>, first: usize) -> SVector<DualSVec64<N>, 12> {
    SVector::from_fn(|i, _| {
        let d = DualSVec64::<N>::from_re(q[i]);
        if (first..first + N).contains(&i) {
            d.derivative(i - first)
        } else {
            d
        }
    })
}

fn eps<const N: usize>(x: &DualSVec64<N>) -> SVector<f64, N> {
    x.eps.0.unwrap_or_else(SVector::zeros)
}

fn re<const R: usize, const C: usize>(m: &SMatrix<DualSVec64<12>, R, C>) -> SMatrix<f64, R, C> {
    m.map(|x| x.value())
}

#[test]
fn dual_foot_positions_give_the_analytic_jacobian() {
    let kin = QuadrupedKinematics::hyq();
    let mut worst = 0.0f64;
    for q in random_configurations(&kin, 100) {
        let (pos, jac) = kin.feet_positions_and_jacobians(&q);
        let dual = kin.feet_positions(&seeded::<12>(&q, 0));
        for l in 0..4 {
            assert_eq!(re(&dual[l]), pos[l], "real part equals the f64 evaluation");
            for r in 0..3 {
                let grad = eps(&dual[l][r]);
                for j in 0..12 {
                    let expected = if j / 3 == l { jac[l][(r, j % 3)] } else { 0.0 };
                    worst = worst.max((grad[j] - expected).abs());
                }
            }
        }
    }
    println!("max |dual - analytic| foot Jacobian: {worst:e}");
    assert!(worst <= 1e-12, "{worst}");
}

#[test]
fn dual_com_gives_the_linear_momentum_matrix() {
    let kin = QuadrupedKinematics::hyq();
    let mut worst = 0.0f64;
    for q in random_configurations(&kin, 50) {
        let t = kin.terms(&q);
        let com = kin.com(&seeded::<12>(&q, 0));
        assert!(max_abs(&re(&com), &t.com) <= 1e-15);
        for r in 0..3 {
            let m_grad = eps(&com[r]) * kin.total_mass();
            for j in 0..12 {
                worst = worst.max((m_grad[j] - t.a_linear[(r, j)]).abs());
            }
        }
    }
    println!("max |M dcom/dq (dual) - A_lin|: {worst:e}");
    assert!(worst <= 1e-12, "{worst}");
}

fn assert_real_part_equal(d: &KinematicsTerms<DualSVec64<12>>, f: &KinematicsTerms<f64>) {
    for l in 0..4 {
        assert_eq!(re(&d.feet_pos[l]), f.feet_pos[l]);
        assert_eq!(re(&d.feet_jac[l]), f.feet_jac[l]);
    }
    assert_eq!(re(&d.com), f.com);
    assert_eq!(re(&d.inertia), f.inertia);
    assert_eq!(re(&d.a_angular), f.a_angular);
    assert_eq!(re(&d.a_linear), f.a_linear);
    assert_eq!(re(&d.j_com_rot), f.j_com_rot);
}

#[test]
fn dual_terms_real_part_equals_f64_and_derivatives_are_consistent() {
    let kin = QuadrupedKinematics::hyq();
    for q in random_configurations(&kin, 20) {
        let f = kin.terms(&q);
        let d = kin.terms(&seeded::<12>(&q, 0));
        assert_real_part_equal(&d, &f);
        // Dual derivatives of the foot positions equal the foot Jacobians, also inside terms.
        for l in 0..4 {
            for r in 0..3 {
                for k in 0..3 {
                    let g = eps(&d.feet_pos[l][r])[3 * l + k];
                    assert!((g - f.feet_jac[l][(r, k)]).abs() <= 1e-12);
                }
            }
        }
        // J^ω_com solves I_c J = A_ang.
        assert!(max_abs(&(f.inertia * f.j_com_rot), &f.a_angular) <= 1e-12);
        // Composite inertia is symmetric positive definite.
        assert_eq!(f.inertia, f.inertia.transpose());
        assert!(f.inertia.cholesky().is_some());
    }
}

/// `A_ang` by its definition, `h = Σ_b [I_b ω_b + m_b (c_b − c) × ċ_b]`, from an independent,
/// naive forward kinematics (nalgebra rotations built from the public joint placements) with
/// body CoM velocities `ċ_b = ∂c_b/∂q` taken from dual numbers, at random configurations.
#[test]
fn a_angular_matches_its_definition() {
    use nalgebra::{Rotation3, Unit};
    use ocs_models::legged::LegJoint;
    type D = DualSVec64<12>;
    let kin = QuadrupedKinematics::hyq();
    let mut worst = 0.0f64;
    for q in random_configurations(&kin, 30) {
        let qd = seeded::<12>(&q, 0);
        let t = kin.terms(&q);
        let com = t.com;
        let mut a_ang = SMatrix::<f64, 3, 12>::zeros();
        for leg in Leg::ALL {
            let (mut rot, mut pos) = (Matrix3::<D>::identity(), Vector3::<D>::zeros());
            let mut axes = [Vector3::zeros(); 3];
            for joint in LegJoint::ALL {
                let (r_o, p_o) = kin.joint_origin(leg, joint);
                let axis = Unit::new_normalize(kin.joint_axis(leg, joint).map(D::from));
                let jq = Rotation3::from_axis_angle(&axis, qd[3 * leg.index() + joint.index()]);
                pos += rot * p_o.map(D::from);
                rot = rot * r_o.map(D::from) * jq.matrix();
                axes[joint.index()] =
                    (rot * kin.joint_axis(leg, joint).map(D::from)).map(|x| x.value());
                let body = kin.leg_body(leg, joint);
                let c_b = rot * body.com.map(D::from) + pos;
                let r = rot.map(|x| x.value());
                let i_b = r * body.inertia * r.transpose();
                let c_re = c_b.map(|x| x.value());
                // Joints up this body's chain: HAA..=this joint.
                for (j, axis) in axes.iter().enumerate().take(joint.index() + 1) {
                    let col = 3 * leg.index() + j;
                    let cdot = Vector3::from_fn(|i, _| eps(&c_b[i])[col]);
                    let h = i_b * axis + (c_re - com).cross(&cdot) * body.mass;
                    let mut column = a_ang.column_mut(col);
                    column += h;
                }
            }
        }
        worst = worst.max(max_abs(&a_ang, &t.a_angular));
    }
    println!("max |A_ang (definition) - A_ang|: {worst:e}");
    assert!(worst <= 1e-12, "{worst}");
}

fn hyq_with(replacements: &[(&str, &str)]) -> String {
    let mut s = HYQ_URDF.to_owned();
    for (from, to) in replacements {
        assert!(s.contains(from), "test setup: `{from}` not in the URDF");
        s = s.replace(from, to);
    }
    s
}

fn assert_same_kinematics(a: &QuadrupedKinematics, b: &QuadrupedKinematics, tol: f64) {
    assert!((a.total_mass() - b.total_mass()).abs() <= tol);
    for q in random_configurations(a, 10) {
        let (ta, tb) = (a.terms(&q), b.terms(&q));
        for l in 0..4 {
            assert!(max_abs(&ta.feet_pos[l], &tb.feet_pos[l]) <= tol);
            assert!(max_abs(&ta.feet_jac[l], &tb.feet_jac[l]) <= tol);
        }
        assert!(max_abs(&ta.com, &tb.com) <= tol);
        assert!(max_abs(&ta.inertia, &tb.inertia) <= tol);
        assert!(max_abs(&ta.a_angular, &tb.a_angular) <= tol);
        assert!(max_abs(&ta.a_linear, &tb.a_linear) <= tol);
        assert!(max_abs(&ta.j_com_rot, &tb.j_com_rot) <= tol);
    }
}

/// Any quadruped URDF works without code changes: renamed links, an extra fixed mount link in
/// a leg chain, a `world` root above the base on a floating joint, a continuous knee.
#[test]
fn urdf_variants_give_the_same_kinematics() {
    let hyq = QuadrupedKinematics::hyq();
    let variant = hyq_with(&[
        // Renamed feet and base.
        ("\"lf_foot\"", "\"LF_FOOT\""),
        ("\"rh_foot\"", "\"RH_FOOT\""),
        ("\"base_link\"", "\"body\""),
        // A massless mount between trunk and LF HAA via a fixed joint with part of the origin.
        (
            r#"<joint name="lf_haa_joint" type="revolute">
    <origin rpy="0 1.57079632679 3.14159265359" xyz="0.3735 0.207 0"/>
    <parent link="trunk"/>"#,
            r#"<link name="lf_mount"/>
  <joint name="lf_mount_joint" type="fixed">
    <origin rpy="0 0 0.3" xyz="0.3 0.2 0"/>
    <parent link="trunk"/>
    <child link="lf_mount"/>
  </joint>
  <joint name="lf_haa_joint" type="revolute">
    <origin rpy="0 1.57079632679 2.84159265359" xyz="0.0735 0.007 0"/>
    <parent link="lf_mount"/>"#,
        ),
        // A continuous right-front knee (same kinematics, no position limits).
        (
            r#"<joint name="rf_kfe_joint" type="revolute">"#,
            r#"<joint name="rf_kfe_joint" type="continuous">"#,
        ),
    ]);
    // The mount origin rotates by yaw 0.3 before translating: rewrite its xyz so the composition
    // equals the original placement: p = (0.3, 0.2, 0) + Rz(0.3) p_rest.
    let (s, c) = 0.3f64.sin_cos();
    let (dx, dy) = (0.3735 - 0.3, 0.207 - 0.2);
    let rest = format!("{} {} 0", c * dx + s * dy, -s * dx + c * dy);
    let variant = variant.replace(r#"xyz="0.0735 0.007 0"/>"#, &format!(r#"xyz="{rest}"/>"#));
    // A world root with mass, above the base on a floating joint: ignored.
    let variant = variant.replace(
        r#"<joint name="floating_base" type="fixed">"#,
        r#"<link name="world"><inertial><mass value="100"/>
    <inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial></link>
  <joint name="world_joint" type="floating">
    <parent link="world"/>
    <child link="body"/>
  </joint>
  <joint name="floating_base" type="fixed">"#,
    );
    let frames = LegFrames {
        base: "body".into(),
        feet: ["LF_FOOT", "rf_foot", "lh_foot", "RH_FOOT"].map(String::from),
    };
    let kin = QuadrupedKinematics::from_urdf_str(&variant, &frames).expect("variant builds");
    assert_eq!(kin.joint_limits()[5].upper, f64::INFINITY);
    assert_same_kinematics(&hyq, &kin, 1e-12);

    // Rooting the tree at the trunk (base_link becomes a child of trunk) folds it the same way.
    let reversed = hyq_with(&[(
        r#"<parent link="base_link"/>
    <child link="trunk"/>"#,
        r#"<parent link="trunk"/>
    <child link="base_link"/>"#,
    )]);
    let kin = QuadrupedKinematics::from_urdf_str(&reversed, &LegFrames::default()).unwrap();
    assert_same_kinematics(&hyq, &kin, 1e-12);
}

/// A synthetic quadruped with analytic answers: HAA about x, HFE and KFE about y, straight links
/// of lengths `l1`, `l2` pointing down at `q = 0`, point masses at the knees and feet.
#[test]
fn synthetic_quadruped_matches_closed_form() {
    let (l1, l2, m_knee, m_foot, m_base) = (0.3, 0.25, 1.0, 0.5, 10.0);
    let hips = [(0.4, 0.2), (0.4, -0.2), (-0.4, 0.2), (-0.4, -0.2)];
    let mut xml = format!(
        r#"<robot name="toy"><link name="base"><inertial><mass value="{m_base}"/>
        <inertia ixx="1" ixy="0" ixz="0" iyy="2" iyz="0" izz="3"/></inertial></link>"#
    );
    for (leg, (x, y)) in Leg::ALL.iter().zip(hips) {
        let n = leg.name();
        xml += &format!(
            r#"<link name="{n}_hip"/>
            <link name="{n}_thigh"><inertial><origin xyz="0 0 -{l1}"/><mass value="{m_knee}"/>
              <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
            <link name="{n}_shank"/>
            <link name="{n}_toe"><inertial><mass value="{m_foot}"/>
              <inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial></link>
            <joint name="{n}_haa" type="continuous"><origin xyz="{x} {y} 0"/><axis xyz="2 0 0"/>
              <parent link="base"/><child link="{n}_hip"/></joint>
            <joint name="{n}_hfe" type="revolute"><axis xyz="0 1 0"/>
              <limit lower="-1" upper="1" effort="10" velocity="5"/>
              <parent link="{n}_hip"/><child link="{n}_thigh"/></joint>
            <joint name="{n}_kfe" type="revolute"><origin xyz="0 0 -{l1}"/><axis xyz="0 1 0"/>
              <limit lower="-2" upper="0" effort="10" velocity="5"/>
              <parent link="{n}_thigh"/><child link="{n}_shank"/></joint>
            <joint name="{n}_ankle" type="fixed"><origin xyz="0 0 -{l2}"/>
              <parent link="{n}_shank"/><child link="{n}_toe"/></joint>"#
        );
    }
    xml += "</robot>";
    let frames = LegFrames {
        base: "base".into(),
        feet: Leg::ALL.map(|l| format!("{}_toe", l.name())),
    };
    let kin = QuadrupedKinematics::from_urdf_str(&xml, &frames).expect("toy builds");
    assert!((kin.total_mass() - (m_base + 4.0 * (m_knee + m_foot))).abs() < 1e-12);
    assert_eq!(kin.joint_limits()[0].lower, f64::NEG_INFINITY);
    let rx = |a: f64| nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), a);
    for q in random_configurations(&kin, 20) {
        let t = kin.terms(&q);
        let mut mc = Vector3::zeros();
        for (l, (x, y)) in hips.iter().enumerate() {
            let (q0, q1, q2) = (q[3 * l], q[3 * l + 1], q[3 * l + 2]);
            let hip = Vector3::new(*x, *y, 0.0);
            let knee = hip + rx(q0) * Vector3::new(-l1 * q1.sin(), 0.0, -l1 * q1.cos());
            let foot =
                knee + rx(q0) * Vector3::new(-l2 * (q1 + q2).sin(), 0.0, -l2 * (q1 + q2).cos());
            assert!((t.feet_pos[l] - foot).norm() < 1e-14);
            mc += knee * m_knee + foot * m_foot;
        }
        assert!((t.com - mc / kin.total_mass()).norm() < 1e-14);
    }
}

#[test]
fn typed_errors_for_bad_quadrupeds() {
    // Missing foot link.
    let frames = LegFrames {
        feet: ["lf_toe", "rf_foot", "lh_foot", "rh_foot"].map(String::from),
        ..LegFrames::default()
    };
    match QuadrupedKinematics::from_urdf_str(HYQ_URDF, &frames) {
        Err(KinematicsError::UnknownLink { role: "foot", link }) => assert_eq!(link, "lf_toe"),
        other => panic!("expected UnknownLink, got {other:?}"),
    }
    // Missing base link.
    let frames = LegFrames {
        base: "pelvis".into(),
        ..LegFrames::default()
    };
    assert!(matches!(
        QuadrupedKinematics::from_urdf_str(HYQ_URDF, &frames),
        Err(KinematicsError::UnknownLink { role: "base", .. })
    ));
    // A foot link removed from the file (its joint too): the URDF parses, the foot is unknown.
    let no_foot = hyq_with(&[
        (
            r#"<link name="lf_foot">"#,
            r#"<link name="lf_foot_removed">"#,
        ),
        (
            r#"<child link="lf_foot"/>"#,
            r#"<child link="lf_foot_removed"/>"#,
        ),
    ]);
    assert!(matches!(
        QuadrupedKinematics::from_urdf_str(&no_foot, &LegFrames::default()),
        Err(KinematicsError::UnknownLink { role: "foot", .. })
    ));
    // A leg with two revolute joints (knee made fixed).
    let two = hyq_with(&[(
        r#"<joint name="lh_kfe_joint" type="revolute">"#,
        r#"<joint name="lh_kfe_joint" type="fixed">"#,
    )]);
    match QuadrupedKinematics::from_urdf_str(&two, &LegFrames::default()) {
        Err(KinematicsError::WrongJointCount {
            leg: Leg::Lh,
            joints,
        }) => {
            assert_eq!(joints, ["lh_haa_joint", "lh_hfe_joint"])
        }
        other => panic!("expected WrongJointCount, got {other:?}"),
    }
    // A prismatic joint on a leg.
    let prismatic = hyq_with(&[(
        r#"<joint name="rf_kfe_joint" type="revolute">"#,
        r#"<joint name="rf_kfe_joint" type="prismatic">"#,
    )]);
    assert!(matches!(
        QuadrupedKinematics::from_urdf_str(&prismatic, &LegFrames::default()),
        Err(KinematicsError::UnsupportedJointOnLeg { leg: Leg::Rf, .. })
    ));
    // A moving joint that leads to no foot.
    let spinning_imu = hyq_with(&[(
        r#"<joint name="trunk_imu_joint" type="fixed">"#,
        r#"<joint name="trunk_imu_joint" type="continuous">"#,
    )]);
    assert!(matches!(
        QuadrupedKinematics::from_urdf_str(&spinning_imu, &LegFrames::default()),
        Err(KinematicsError::MovingJointOffLegs { .. })
    ));
    // Two feet on one chain.
    let frames = LegFrames {
        feet: ["lf_foot", "lf_foot", "lh_foot", "rh_foot"].map(String::from),
        ..LegFrames::default()
    };
    assert!(matches!(
        QuadrupedKinematics::from_urdf_str(HYQ_URDF, &frames),
        Err(KinematicsError::SharedJoint {
            first: Leg::Lf,
            second: Leg::Rf,
            ..
        })
    ));
    // A foot that is not below the base: a `world` link above the base on a floating joint.
    let with_world = hyq_with(&[(
        r#"<joint name="floating_base" type="fixed">"#,
        r#"<link name="world"/>
  <joint name="world_joint" type="floating">
    <parent link="world"/>
    <child link="base_link"/>
  </joint>
  <joint name="floating_base" type="fixed">"#,
    )]);
    let frames = LegFrames {
        feet: ["lf_foot", "rf_foot", "world", "rh_foot"].map(String::from),
        ..LegFrames::default()
    };
    assert!(matches!(
        QuadrupedKinematics::from_urdf_str(&with_world, &frames),
        Err(KinematicsError::FootNotBelowBase { leg: Leg::Lh, .. })
    ));
    // A base link hanging from a moving joint.
    let frames = LegFrames {
        base: "lf_upperleg".into(),
        ..LegFrames::default()
    };
    assert!(matches!(
        QuadrupedKinematics::from_urdf_str(HYQ_URDF, &frames),
        Err(KinematicsError::MovingJointAboveBase { .. })
    ));
    // Malformed URDF surfaces as a URDF error.
    let bad = hyq_with(&[(r#"<mass value="60.96"/>"#, r#"<mass value="sixty"/>"#)]);
    assert!(matches!(
        QuadrupedKinematics::from_urdf_str(&bad, &LegFrames::default()),
        Err(KinematicsError::Urdf(_))
    ));
    // Errors read well.
    let msg = QuadrupedKinematics::from_urdf_str(&two, &LegFrames::default())
        .unwrap_err()
        .to_string();
    assert!(msg.contains("lh") && msg.contains("expected 3"), "{msg}");
}

/// Timing of one full evaluation (not an assertion): `cargo test --release --test
/// hyq_kinematics_reference -- --ignored --nocapture timing`.
#[test]
#[ignore]
fn timing() {
    use std::hint::black_box;
    use std::time::Instant;
    let kin = QuadrupedKinematics::hyq();
    let qs = random_configurations(&kin, 64);
    /// Minimum over 7 repetitions of the mean time per call, to be robust to a busy machine.
    fn min_ns(qs_len: usize, mut f: impl FnMut(usize)) -> f64 {
        let n = 20_000;
        (0..7)
            .map(|_| {
                let start = Instant::now();
                for i in 0..n {
                    f(i % qs_len);
                }
                start.elapsed().as_nanos() as f64 / n as f64
            })
            .fold(f64::INFINITY, f64::min)
    }
    fn run<S: Scalar>(kin: &QuadrupedKinematics, qs: &[SVector<S, 12>], label: &str) {
        let mut out = KinematicsTerms::<S>::zeros();
        let terms = min_ns(qs.len(), |i| {
            kin.terms_into(black_box(&qs[i]), &mut out);
            black_box(&out);
        });
        let feet = min_ns(qs.len(), |i| {
            black_box(kin.feet_positions_and_jacobians(black_box(&qs[i])));
        });
        println!("{label}: terms_into {terms:.0} ns/eval, feet+Jacobians {feet:.0} ns/eval");
    }
    run(&kin, &qs, "f64");
    let duals: Vec<SVector<DualSVec64<8>, 12>> = qs.iter().map(|q| seeded::<8>(q, 0)).collect();
    run(&kin, &duals, "DualSVec64<8>");
    let duals: Vec<SVector<DualSVec64<12>, 12>> = qs.iter().map(|q| seeded::<12>(q, 0)).collect();
    run(&kin, &duals, "DualSVec64<12>");
}
