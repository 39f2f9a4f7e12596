//! Bringing one's own quadruped: the checks on the feet (three-joint chains ending at the foot,
//! away from the knee axis, legs in the order LF, RF, LH, RH by hip position), the joint
//! mapping, and the joint-limit check, on small synthetic URDFs and on HyQ.

use nalgebra::{SVector, Vector3};
use ocs_models::legged::{
    foot_candidates, joint_index, JointLimitError, KinematicsError, Leg, LegFrames, LegJoint,
    QuadrupedKinematics, UrdfRobot, HYQ_STANDING_Q, HYQ_URDF,
};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Thigh and shank lengths of the synthetic robot \[m\].
const L1: f64 = 0.3;
const L2: f64 = 0.25;

/// How the synthetic legs end.
#[derive(Clone, Copy, PartialEq)]
enum Ending {
    /// A `{p}_foot` link fixed `L2` below the shank frame (the usual layout).
    Foot,
    /// No foot link: the shank is the leaf (its frame sits on the knee axis).
    ShankOnly,
    /// A foot link with a `{p}_foot_sensor` link fixed below it.
    FootWithChild,
}

/// A minimal quadruped: base link `base`, per leg (prefix `p`, hip at `(x, y, 0)`) the joints
/// `{p}_haa` (about x; continuous for the first leg), `{p}_hfe`, `{p}_kfe` (about y) and the
/// links `{p}_hip`, `{p}_thigh`, `{p}_shank` (frame on the knee), `{p}_foot`; legs straight
/// down at `q = 0`.
fn toy(prefixes: [&str; 4], hips: [(f64, f64); 4], ending: Ending) -> String {
    let mass = |m: f64| {
        format!(
            r#"<inertial><mass value="{m}"/>
            <inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial>"#
        )
    };
    let mut xml = String::from(
        r#"<robot name="toy"><link name="base"><inertial><mass value="10"/>
        <inertia ixx="1" ixy="0" ixz="0" iyy="2" iyz="0" izz="3"/></inertial></link>"#,
    );
    for (i, (p, (x, y))) in prefixes.iter().zip(hips).enumerate() {
        let haa = if i == 0 {
            r#"type="continuous">"#.to_owned()
        } else {
            r#"type="revolute"><limit lower="-0.5" upper="0.5" effort="10" velocity="5"/>"#
                .to_owned()
        };
        xml += &format!(
            r#"<link name="{p}_hip">{m1}</link><link name="{p}_thigh">{m1}</link>
            <link name="{p}_shank">{m1}</link>
            <joint name="{p}_haa" {haa}<origin xyz="{x} {y} 0"/><axis xyz="1 0 0"/>
              <parent link="base"/><child link="{p}_hip"/></joint>
            <joint name="{p}_hfe" type="revolute"><axis xyz="0 1 0"/>
              <limit lower="-1" upper="1.5" effort="10" velocity="5"/>
              <parent link="{p}_hip"/><child link="{p}_thigh"/></joint>
            <joint name="{p}_kfe" type="revolute"><origin xyz="0 0 -{L1}"/><axis xyz="0 1 0"/>
              <limit lower="-2.5" upper="-0.1" effort="10" velocity="5"/>
              <parent link="{p}_thigh"/><child link="{p}_shank"/></joint>"#,
            m1 = mass(1.0),
        );
        if ending != Ending::ShankOnly {
            xml += &format!(
                r#"<link name="{p}_foot">{m}</link>
                <joint name="{p}_foot_fixed" type="fixed"><origin xyz="0 0 -{L2}"/>
                  <parent link="{p}_shank"/><child link="{p}_foot"/></joint>"#,
                m = mass(0.1),
            );
        }
        if ending == Ending::FootWithChild {
            xml += &format!(
                r#"<link name="{p}_foot_sensor"/>
                <joint name="{p}_sensor_fixed" type="fixed"><origin xyz="0 0 -0.01"/>
                  <parent link="{p}_foot"/><child link="{p}_foot_sensor"/></joint>"#
            );
        }
    }
    xml + "</robot>"
}

/// The usual layout: legs `lf, rf, lh, rh` at the corners of a 0.8 m × 0.4 m rectangle.
const CORNERS: [(f64, f64); 4] = [(0.4, 0.2), (0.4, -0.2), (-0.4, 0.2), (-0.4, -0.2)];
const PREFIXES: [&str; 4] = ["lf", "rf", "lh", "rh"];

fn frames(base: &str, feet: [&str; 4]) -> LegFrames {
    LegFrames {
        base: base.into(),
        feet: feet.map(String::from),
    }
}

fn toy_feet(suffix: &str) -> [String; 4] {
    PREFIXES.map(|p| format!("{p}_{suffix}"))
}

fn build(xml: &str, feet: [String; 4]) -> Result<QuadrupedKinematics, KinematicsError> {
    QuadrupedKinematics::from_urdf_str(
        xml,
        &LegFrames {
            base: "base".into(),
            feet,
        },
    )
}

#[test]
fn synthetic_quadruped_builds_with_its_joint_mapping() {
    let xml = toy(PREFIXES, CORNERS, Ending::Foot);
    let kin = build(&xml, toy_feet("foot")).expect("toy builds");
    let mapping = kin.joint_mapping();
    for (i, j) in mapping.iter().enumerate() {
        let (leg, role) = (Leg::ALL[i / 3], LegJoint::ALL[i % 3]);
        assert_eq!(
            (j.leg, j.role, j.index),
            (leg, role, joint_index(leg, role))
        );
        let suffix = ["haa", "hfe", "kfe"][i % 3];
        assert_eq!(j.name, format!("{}_{suffix}", PREFIXES[i / 3]));
        // Legs straight down at q = 0: HAA about x at the hip, HFE about y at the hip, KFE
        // about y at the knee.
        let (x, y) = CORNERS[i / 3];
        let expected_pos = Vector3::new(x, y, if role == LegJoint::Kfe { -L1 } else { 0.0 });
        assert!((j.position - expected_pos).norm() < 1e-15, "{}", j.name);
        let expected_axis = if role == LegJoint::Haa {
            Vector3::x()
        } else {
            Vector3::y()
        };
        assert!((j.axis - expected_axis).norm() < 1e-15, "{}", j.name);
    }
    // The first leg's HAA is continuous, the others' revolute with their limits.
    assert!(mapping[0].continuous && mapping[0].limits.lower == f64::NEG_INFINITY);
    assert!(!mapping[3].continuous);
    assert_eq!(
        (mapping[3].limits.lower, mapping[3].limits.upper),
        (-0.5, 0.5)
    );
    assert_eq!(
        (mapping[5].limits.lower, mapping[5].limits.upper),
        (-2.5, -0.1)
    );
    // The foot sits L2 below the knee.
    let t = kin.terms(&SVector::zeros());
    assert!((t.feet_pos[0] - Vector3::new(0.4, 0.2, -L1 - L2)).norm() < 1e-15);
}

#[test]
fn joint_limits_are_checked_joint_by_joint() {
    let xml = toy(PREFIXES, CORNERS, Ending::Foot);
    let kin = build(&xml, toy_feet("foot")).unwrap();
    let mid = kin.middle_of_limits();
    assert_eq!(mid[0], 0.0, "continuous joint: 0");
    assert_eq!(mid[3], 0.0);
    assert!((mid[4] - 0.25).abs() < 1e-15 && (mid[5] + 1.3).abs() < 1e-15);
    kin.check_joint_limits(&mid).expect("the middle is inside");

    // Bounds are inclusive; a continuous joint takes any finite angle.
    let mut q = mid;
    q[0] = 40.0;
    q[3] = 0.5;
    q[5] = -2.5;
    kin.check_joint_limits(&q).expect("bounds and continuous");

    // The first violation in joint-vector order is reported, with its joint.
    let mut q = mid;
    q[8] = 0.2; // LH KFE, above its upper limit.
    q[10] = 2.0; // RH HFE, also out, later in the vector.
    assert_eq!(
        kin.check_joint_limits(&q),
        Err(JointLimitError {
            leg: Leg::Lh,
            role: LegJoint::Kfe,
            index: 8,
            joint: "lh_kfe".into(),
            value: 0.2,
            lower: -2.5,
            upper: -0.1,
        })
    );
    let msg = kin.check_joint_limits(&q).unwrap_err().to_string();
    assert!(
        msg.contains("`lh_kfe`") && msg.contains("lh KFE") && msg.contains("[-2.5, -0.1]"),
        "{msg}"
    );
    // Not a number is outside any limits, a continuous joint's too.
    let mut q = mid;
    q[0] = f64::NAN;
    assert!(matches!(
        kin.check_joint_limits(&q),
        Err(JointLimitError { index: 0, .. })
    ));
    q[0] = f64::INFINITY;
    assert!(kin.check_joint_limits(&q).is_err());
}

#[test]
fn swapped_feet_are_rejected_with_the_right_order() {
    let xml = toy(PREFIXES, CORNERS, Ending::Foot);
    // Front legs swapped.
    let given = ["rf_foot", "lf_foot", "lh_foot", "rh_foot"].map(String::from);
    match build(&xml, given.clone()) {
        Err(KinematicsError::LegOrder { seen_as, suggested }) => {
            assert_eq!(seen_as, [Leg::Rf, Leg::Lf, Leg::Lh, Leg::Rh]);
            assert_eq!(suggested, toy_feet("foot"));
        }
        other => panic!("expected LegOrder, got {other:?}"),
    }
    let msg = build(&xml, given).unwrap_err().to_string();
    assert!(
        msg.contains("`rf_foot` given as LF is RF")
            && msg.contains("`lf_foot` given as RF is LF")
            && !msg.contains("lh_foot` given")
            && msg.contains("lf_foot,rf_foot,lh_foot,rh_foot"),
        "{msg}"
    );
}

/// Unitree names its legs FR, FL, RR, RL, with R for "rear" as well as "right": the hind legs
/// are RL (left) and RR (right). Giving them in Unitree's own order is caught.
#[test]
fn unitree_naming_is_checked_by_geometry() {
    let prefixes = ["FL", "FR", "RL", "RR"];
    let xml = toy(prefixes, CORNERS, Ending::Foot);
    let right = prefixes.map(|p| format!("{p}_foot"));
    build(&xml, right.clone()).expect("FL, FR, RL, RR is LF, RF, LH, RH");
    let unitree_order = ["FR_foot", "FL_foot", "RR_foot", "RL_foot"].map(String::from);
    match build(&xml, unitree_order) {
        Err(KinematicsError::LegOrder {
            seen_as, suggested, ..
        }) => {
            assert_eq!(seen_as, [Leg::Rf, Leg::Lf, Leg::Rh, Leg::Lh]);
            assert_eq!(suggested, right);
        }
        other => panic!("expected LegOrder, got {other:?}"),
    }
    // Hind legs read as RL = right-left: LH and RH swapped.
    let swapped_hind = ["FL_foot", "FR_foot", "RR_foot", "RL_foot"].map(String::from);
    let msg = build(&xml, swapped_hind).unwrap_err().to_string();
    assert!(
        msg.contains("`RR_foot` given as LH is RH") && msg.contains("`RL_foot` given as RH is LH"),
        "{msg}"
    );
}

/// Any permutation of the feet of robots with random proportions and a base origin anywhere
/// inside or outside the body is accepted exactly when it is the identity, and the suggested
/// order is always the right one.
#[test]
fn leg_order_property_over_random_layouts_and_permutations() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    for _ in 0..40 {
        let (hx, hy) = (rng.random_range(0.05..0.6), rng.random_range(0.03..0.3));
        let (ox, oy) = (rng.random_range(-0.8..0.8), rng.random_range(-0.4..0.4));
        // Front hips may be wider or narrower than hind ones.
        let (wf, wh) = (rng.random_range(0.5..1.5), rng.random_range(0.5..1.5));
        let hips = [
            (ox + hx, oy + wf * hy),
            (ox + hx, oy - wf * hy),
            (ox - hx, oy + wh * hy),
            (ox - hx, oy - wh * hy),
        ];
        let xml = toy(PREFIXES, hips, Ending::Foot);
        let right = toy_feet("foot");
        build(&xml, right.clone()).unwrap_or_else(|e| panic!("{hips:?}: {e}"));
        let mut perm = [0, 1, 2, 3];
        perm.shuffle(&mut rng);
        let given = perm.map(|i| right[i].clone());
        match build(&xml, given) {
            Ok(_) => assert_eq!(perm, [0, 1, 2, 3]),
            Err(KinematicsError::LegOrder {
                seen_as, suggested, ..
            }) => {
                assert_ne!(perm, [0, 1, 2, 3]);
                assert_eq!(seen_as, perm.map(|i| Leg::ALL[i]));
                assert_eq!(suggested, right);
            }
            Err(e) => panic!("{hips:?} {perm:?}: {e}"),
        }
    }
}

#[test]
fn hips_not_at_four_corners_cannot_be_told_apart() {
    // Two legs on the left-hind corner.
    let hips = [(0.4, 0.2), (0.4, -0.2), (-0.4, 0.2), (-0.3, 0.25)];
    let xml = toy(PREFIXES, hips, Ending::Foot);
    match build(&xml, toy_feet("foot")) {
        Err(KinematicsError::LegGeometry { hips }) => {
            assert_eq!(hips[0], [0.4, 0.2, 0.0]);
            assert_eq!(hips[3], [-0.3, 0.25, 0.0]);
        }
        other => panic!("expected LegGeometry, got {other:?}"),
    }
    // A hip on the centre line (a pair of legs on the body's axis).
    let hips = [(0.4, 0.2), (0.4, -0.2), (-0.4, 0.0), (-0.4, 0.0)];
    let xml = toy(PREFIXES, hips, Ending::Foot);
    let err = build(&xml, toy_feet("foot")).unwrap_err();
    assert!(matches!(err, KinematicsError::LegGeometry { .. }), "{err}");
    assert!(
        err.to_string().contains("cannot tell the legs apart"),
        "{err}"
    );
}

#[test]
fn a_knee_link_named_as_the_foot_is_rejected() {
    let xml = toy(PREFIXES, CORNERS, Ending::Foot);
    let mut feet = toy_feet("foot");
    feet[2] = "lh_shank".into();
    match build(&xml, feet.clone()) {
        Err(KinematicsError::FootOnKneeAxis {
            leg,
            foot,
            knee_joint,
            distance,
            below,
        }) => {
            assert_eq!(
                (leg, foot.as_str(), knee_joint.as_str()),
                (Leg::Lh, "lh_shank", "lh_kfe")
            );
            assert_eq!(distance, 0.0);
            assert_eq!(below, ["lh_foot"]);
        }
        other => panic!("expected FootOnKneeAxis, got {other:?}"),
    }
    let msg = build(&xml, feet).unwrap_err().to_string();
    assert!(
        msg.contains("`lh_shank`") && msg.contains("knee") && msg.contains("lh_foot"),
        "{msg}"
    );

    // A robot without foot links: the shank is a leaf, yet still on the knee axis.
    let xml = toy(PREFIXES, CORNERS, Ending::ShankOnly);
    let err = build(&xml, toy_feet("shank")).unwrap_err();
    match &err {
        KinematicsError::FootOnKneeAxis { leg, below, .. } => {
            assert_eq!(*leg, Leg::Lf);
            assert!(below.is_empty());
        }
        other => panic!("expected FootOnKneeAxis, got {other:?}"),
    }
    assert!(err.to_string().contains("add a foot link"), "{err}");

    // The thigh has two joints above it.
    let xml = toy(PREFIXES, CORNERS, Ending::Foot);
    let mut feet = toy_feet("foot");
    feet[1] = "rf_thigh".into();
    match build(&xml, feet) {
        Err(KinematicsError::WrongJointCount { leg, joints }) => {
            assert_eq!(leg, Leg::Rf);
            assert_eq!(joints, ["rf_haa", "rf_hfe"]);
        }
        other => panic!("expected WrongJointCount, got {other:?}"),
    }
}

#[test]
fn a_foot_must_be_the_end_of_its_leg() {
    let xml = toy(PREFIXES, CORNERS, Ending::FootWithChild);
    match build(&xml, toy_feet("foot")) {
        Err(KinematicsError::FootNotLast { leg, foot, below }) => {
            assert_eq!((leg, foot.as_str()), (Leg::Lf, "lf_foot"));
            assert_eq!(below, ["lf_foot_sensor"]);
        }
        other => panic!("expected FootNotLast, got {other:?}"),
    }
    // The last link is accepted, and gives the same legs 1 cm lower.
    let kin = build(&xml, toy_feet("foot_sensor")).expect("last links are feet");
    let z = kin.terms(&SVector::<f64, 12>::zeros()).feet_pos[3].z;
    assert!((z - (-L1 - L2 - 0.01)).abs() < 1e-15);
}

#[test]
fn foot_candidates_lists_leaves_three_joints_down() {
    let xml = toy(["FL", "FR", "RL", "RR"], CORNERS, Ending::Foot);
    let robot = UrdfRobot::parse(&xml).unwrap();
    assert_eq!(
        foot_candidates(&robot, "base").unwrap(),
        ["FL_foot", "FR_foot", "RL_foot", "RR_foot"]
    );
    // The shank is not a leaf when a foot hangs below it; a leaf shank is a candidate (and
    // then rejected by the knee-axis check).
    let xml = toy(PREFIXES, CORNERS, Ending::ShankOnly);
    let robot = UrdfRobot::parse(&xml).unwrap();
    assert_eq!(foot_candidates(&robot, "base").unwrap(), toy_feet("shank"));
    assert!(matches!(
        foot_candidates(&robot, "pelvis"),
        Err(KinematicsError::UnknownLink { role: "base", .. })
    ));
    let hyq = UrdfRobot::parse(HYQ_URDF).unwrap();
    assert_eq!(
        foot_candidates(&hyq, "base_link").unwrap(),
        ["lf_foot", "rf_foot", "lh_foot", "rh_foot"]
    );
}

#[test]
fn hyq_passes_the_checks_with_its_joint_mapping() {
    let kin = QuadrupedKinematics::hyq();
    let mapping = kin.joint_mapping();
    let names: Vec<&str> = mapping.iter().map(|j| j.name.as_str()).collect();
    assert_eq!(
        names,
        [
            "lf_haa_joint",
            "lf_hfe_joint",
            "lf_kfe_joint",
            "rf_haa_joint",
            "rf_hfe_joint",
            "rf_kfe_joint",
            "lh_haa_joint",
            "lh_hfe_joint",
            "lh_kfe_joint",
            "rh_haa_joint",
            "rh_hfe_joint",
            "rh_kfe_joint",
        ]
    );
    // Limits as in the URDF (lf and lh knees bend opposite ways).
    let lf_kfe = &mapping[joint_index(Leg::Lf, LegJoint::Kfe)];
    assert_eq!(
        (lf_kfe.limits.lower, lf_kfe.limits.upper),
        (-2.44346095279, -0.349065850399)
    );
    let lh_kfe = &mapping[joint_index(Leg::Lh, LegJoint::Kfe)];
    assert_eq!(
        (lh_kfe.limits.lower, lh_kfe.limits.upper),
        (0.349065850399, 2.44346095279)
    );
    assert!(mapping.iter().all(|j| !j.continuous));
    // Hips at the corners (HAA origins), HAA axes along ∓x, HFE and KFE along y at q = 0.
    for leg in Leg::ALL {
        let haa = &mapping[joint_index(leg, LegJoint::Haa)];
        let sx = if matches!(leg, Leg::Lf | Leg::Rf) {
            1.0
        } else {
            -1.0
        };
        let sy = if matches!(leg, Leg::Lf | Leg::Lh) {
            1.0
        } else {
            -1.0
        };
        assert!((haa.position - Vector3::new(sx * 0.3735, sy * 0.207, 0.0)).norm() < 1e-12);
        assert!(
            (haa.axis - Vector3::new(-sy, 0.0, 0.0)).norm() < 1e-10,
            "{:?}",
            haa.axis
        );
        for role in [LegJoint::Hfe, LegJoint::Kfe] {
            let j = &mapping[joint_index(leg, role)];
            assert!(
                (j.axis - Vector3::y()).norm() < 1e-10,
                "{}: {:?}",
                j.name,
                j.axis
            );
        }
    }
    // Standing is inside the limits, zero is not (the knees cannot straighten fully).
    kin.check_joint_limits(&SVector::from(HYQ_STANDING_Q))
        .expect("standing is within limits");
    let err = kin.check_joint_limits(&SVector::zeros()).unwrap_err();
    assert_eq!((err.joint.as_str(), err.index), ("lf_kfe_joint", 2));
    kin.check_joint_limits(&kin.middle_of_limits()).unwrap();
}

#[test]
fn hyq_with_wrong_feet_is_rejected() {
    let swapped = frames("base_link", ["lf_foot", "rf_foot", "rh_foot", "lh_foot"]);
    match QuadrupedKinematics::from_urdf_str(HYQ_URDF, &swapped) {
        Err(KinematicsError::LegOrder { suggested, .. }) => {
            assert_eq!(suggested, LegFrames::default().feet)
        }
        other => panic!("expected LegOrder, got {other:?}"),
    }
    let knee = frames(
        "base_link",
        ["lf_foot", "rf_lowerleg", "lh_foot", "rh_foot"],
    );
    match QuadrupedKinematics::from_urdf_str(HYQ_URDF, &knee) {
        Err(KinematicsError::FootOnKneeAxis {
            leg,
            knee_joint,
            below,
            ..
        }) => {
            assert_eq!((leg, knee_joint.as_str()), (Leg::Rf, "rf_kfe_joint"));
            assert_eq!(below, ["rf_foot"]);
        }
        other => panic!("expected FootOnKneeAxis, got {other:?}"),
    }
}
