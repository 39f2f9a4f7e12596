//! A small, strict URDF reader: the kinematic tree and mass properties, nothing else.
//!
//! Only what rigid-body kinematics and dynamics need is read: links with their `<inertial>`
//! (mass, CoM origin, inertia tensor) and joints with type, parent, child, `<origin>`, `<axis>`
//! and `<limit>`. Visuals, collisions, transmissions and `<gazebo>` blocks are ignored. Malformed
//! input gives a typed [`UrdfError`] naming the element (and its line), never a panic.
//!
//! URDF conventions kept verbatim:
//! - `<origin xyz rpy>` maps child-frame coordinates into the parent frame,
//!   `x_parent = R x_child + xyz` with `R = Rz(yaw) · Ry(pitch) · Rx(roll)` (fixed-axis roll,
//!   pitch, yaw); a missing `<origin>` or attribute is zero.
//! - `<inertia>` gives the tensor about the link CoM in the axes of the inertial `<origin>`:
//!   `I = [[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]]` (products of inertia enter with
//!   a plus sign, as written).
//! - A missing `<axis>` is `(1, 0, 0)`; `<limit>` is required for revolute and prismatic joints,
//!   with `lower`/`upper` defaulting to 0 and `effort`/`velocity` required (as in urdfdom).
//! - The links must form one tree: unique names, at most one parent joint per link, one root.
//!
//! Physical sense is checked too ([`UrdfError::Mass`], [`UrdfError::Inertia`],
//! [`UrdfError::Limit`], [`UrdfError::ZeroAxis`]): a mass in `(0, 10⁶]` kg, an inertia tensor
//! that is symmetric positive semi-definite with principal moments ≤ 10⁶ kg m² (singular
//! tensors are accepted: real URDFs, HyQ's among them, use point masses and rank-one
//! placeholders for dummy links), `lower ≤ upper`, velocity and effort limits ≥ 0, and a
//! nonzero axis for moving joints. [`UrdfRobot::from_parts`] runs the same checks.

use nalgebra::{Matrix3, Vector3};
use roxmltree::{Document, Node};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use thiserror::Error;

/// The HyQ quadruped description (IIT Dynamic Legged Systems lab), embedded in the crate.
///
/// A verbatim copy of `hyq_no_sensors.urdf` from example-robot-data 5.0.0, licensed under the
/// Apache License 2.0 (the example-robot-data package as a whole is BSD-3-Clause); provenance,
/// checksum and licence texts are in `ocs-models/data/hyq/` (see `NOTICE.md` there). Meshes are
/// not included; kinematics and dynamics do not need them.
pub const HYQ_URDF: &str = include_str!("../../data/hyq/hyq.urdf");

/// Why a URDF could not be read.
#[derive(Debug, Error)]
pub enum UrdfError {
    /// The file could not be read.
    #[error("cannot read URDF file {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The underlying I/O error.
        #[source]
        source: std::io::Error,
    },
    /// The text is not well-formed XML.
    #[error("URDF is not well-formed XML: {0}")]
    Xml(#[from] roxmltree::Error),
    /// The root element is not `<robot>`.
    #[error("URDF root element is <{found}>, expected <robot>")]
    NotARobot {
        /// The tag name found at the root.
        found: String,
    },
    /// A required child element is missing.
    #[error("line {line}: <{parent}> `{name}` has no <{element}> element")]
    MissingElement {
        /// The element that should contain it (`link`, `joint`, `inertial`).
        parent: &'static str,
        /// Name of the link or joint concerned.
        name: String,
        /// The missing element.
        element: &'static str,
        /// Line of the parent element in the file.
        line: u32,
    },
    /// A required attribute is missing.
    #[error("line {line}: <{element}> has no `{attribute}` attribute (in `{context}`)")]
    MissingAttribute {
        /// The element.
        element: &'static str,
        /// The missing attribute.
        attribute: &'static str,
        /// Name of the enclosing link or joint (empty when that name is the missing attribute).
        context: String,
        /// Line of the element.
        line: u32,
    },
    /// An attribute is not a finite number, or not the expected count of numbers.
    #[error(
        "line {line}: <{element} {attribute}=\"{value}\"> is not {expected} finite number(s) \
         (in `{context}`)"
    )]
    BadNumber {
        /// The element.
        element: &'static str,
        /// The attribute.
        attribute: &'static str,
        /// The text found.
        value: String,
        /// How many numbers were expected.
        expected: usize,
        /// Name of the enclosing link or joint.
        context: String,
        /// Line of the element.
        line: u32,
    },
    /// A joint type other than revolute, continuous, prismatic, fixed, floating, planar.
    #[error("line {line}: joint `{joint}` has unknown type `{found}`")]
    UnknownJointType {
        /// The joint.
        joint: String,
        /// The type found.
        found: String,
        /// Line of the joint.
        line: u32,
    },
    /// A revolute or prismatic joint without `<limit>`.
    #[error("line {line}: {joint_type:?} joint `{joint}` has no <limit> element")]
    MissingLimit {
        /// The joint.
        joint: String,
        /// Its type.
        joint_type: JointType,
        /// Line of the joint.
        line: u32,
    },
    /// Two links share a name.
    #[error("duplicate link name `{0}`")]
    DuplicateLink(String),
    /// Two joints share a name.
    #[error("duplicate joint name `{0}`")]
    DuplicateJoint(String),
    /// A joint names a parent or child link that does not exist.
    #[error("joint `{joint}` refers to unknown link `{link}`")]
    UnknownLink {
        /// The joint.
        joint: String,
        /// The missing link.
        link: String,
    },
    /// A link is the child of more than one joint.
    #[error("link `{link}` is the child of two joints, `{first}` and `{second}`")]
    MultipleParents {
        /// The link.
        link: String,
        /// The first parent joint.
        first: String,
        /// The second parent joint.
        second: String,
    },
    /// A link's mass is not in `(0, 10⁶]` kg.
    #[error("{}link `{link}` has mass {mass:e} kg; a mass must be in (0, 1e6] kg", at(*line))]
    Mass {
        /// The link.
        link: String,
        /// The mass given.
        mass: f64,
        /// Line of its `<mass>` element (`None` for [`UrdfRobot::from_parts`]).
        line: Option<u32>,
    },
    /// A link's inertia tensor is not positive semi-definite, or absurdly large.
    #[error(
        "{}link `{link}` has an inertia tensor with principal moments [{:e}, {:e}, {:e}] kg m²; \
         they must be ≥ 0 (positive semi-definite) and ≤ 1e6",
        at(*line), moments[0], moments[1], moments[2]
    )]
    Inertia {
        /// The link.
        link: String,
        /// Eigenvalues of the tensor, ascending.
        moments: [f64; 3],
        /// Line of its `<inertia>` element (`None` for [`UrdfRobot::from_parts`]).
        line: Option<u32>,
    },
    /// A joint limit makes no physical sense.
    #[error("{}joint `{joint}` <limit>: {problem}", at(*line))]
    Limit {
        /// The joint.
        joint: String,
        /// What is wrong.
        problem: LimitProblem,
        /// Line of its `<limit>` element (`None` for [`UrdfRobot::from_parts`]).
        line: Option<u32>,
    },
    /// A revolute, continuous, prismatic or planar joint with the axis `0 0 0`.
    #[error("{}joint `{joint}` has the zero vector as its axis", at(*line))]
    ZeroAxis {
        /// The joint.
        joint: String,
        /// Line of the joint (`None` for [`UrdfRobot::from_parts`]).
        line: Option<u32>,
    },
    /// The links do not form a single tree (no root, several roots, or a cycle).
    #[error(
        "links do not form one tree: roots {roots:?}, {unreachable} link(s) unreachable from \
         the first root"
    )]
    NotATree {
        /// Links without a parent joint.
        roots: Vec<String>,
        /// Links not reachable from the first root (links on a cycle).
        unreachable: usize,
    },
}

/// What is wrong with a joint's `<limit>` ([`UrdfError::Limit`]).
#[derive(Debug, Clone, Copy, PartialEq, Error)]
pub enum LimitProblem {
    /// `lower > upper`.
    #[error("lower {lower} > upper {upper}")]
    Inverted {
        /// The lower limit.
        lower: f64,
        /// The upper limit.
        upper: f64,
    },
    /// A negative velocity limit.
    #[error("velocity {0} < 0")]
    NegativeVelocity(f64),
    /// A negative effort limit.
    #[error("effort {0} < 0")]
    NegativeEffort(f64),
}

/// `"line N: "` or nothing.
fn at(line: Option<u32>) -> String {
    line.map_or_else(String::new, |l| format!("line {l}: "))
}

/// The largest mass and principal moment of inertia accepted \[kg, kg m²\].
const MAX_MASS: f64 = 1e6;

/// Checks a link's mass properties ([`UrdfError::Mass`], [`UrdfError::Inertia`]).
fn check_inertial(
    link: &str,
    inertial: &Inertial,
    lines: Option<(u32, u32)>,
) -> Result<(), UrdfError> {
    let m = inertial.mass;
    if !(m.is_finite() && m > 0.0 && m <= MAX_MASS) {
        return Err(UrdfError::Mass {
            link: link.to_owned(),
            mass: m,
            line: lines.map(|l| l.0),
        });
    }
    let i = inertial.inertia.matrix();
    let mut moments = [f64::NAN; 3];
    if i.iter().all(|v| v.is_finite()) {
        let mut e: Vec<f64> = i.symmetric_eigenvalues().iter().copied().collect();
        e.sort_by(f64::total_cmp);
        moments.copy_from_slice(&e);
    }
    // Round-off of a singular tensor gives eigenvalues of order −ε·‖I‖.
    let tol = 1e-9 * moments[2].abs() + 1e-15;
    let ok = moments.iter().all(|v| v.is_finite()) && moments[0] >= -tol && moments[2] <= MAX_MASS;
    if !ok {
        return Err(UrdfError::Inertia {
            link: link.to_owned(),
            moments,
            line: lines.map(|l| l.1),
        });
    }
    Ok(())
}

/// Checks a joint's limit and axis ([`UrdfError::Limit`], [`UrdfError::ZeroAxis`]).
fn check_joint(joint: &UrdfJoint, lines: Option<(u32, u32)>) -> Result<(), UrdfError> {
    if let Some(l) = &joint.limit {
        let problem = if l.lower > l.upper || l.lower.is_nan() || l.upper.is_nan() {
            Some(LimitProblem::Inverted {
                lower: l.lower,
                upper: l.upper,
            })
        } else if l.velocity < 0.0 || l.velocity.is_nan() {
            Some(LimitProblem::NegativeVelocity(l.velocity))
        } else if l.effort < 0.0 || l.effort.is_nan() {
            Some(LimitProblem::NegativeEffort(l.effort))
        } else {
            None
        };
        if let Some(problem) = problem {
            return Err(UrdfError::Limit {
                joint: joint.name.clone(),
                problem,
                line: lines.map(|l| l.1),
            });
        }
    }
    let moving = !matches!(joint.joint_type, JointType::Fixed | JointType::Floating);
    if moving && joint.axis.iter().all(|&a| a == 0.0) {
        return Err(UrdfError::ZeroAxis {
            joint: joint.name.clone(),
            line: lines.map(|l| l.0),
        });
    }
    Ok(())
}

/// A rigid placement as written in URDF `<origin xyz rpy>`.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Pose {
    /// Translation `xyz` \[m\].
    pub xyz: [f64; 3],
    /// Fixed-axis roll, pitch, yaw \[rad\].
    pub rpy: [f64; 3],
}

impl Pose {
    /// The rotation `R = Rz(yaw) · Ry(pitch) · Rx(roll)` (URDF convention), mapping child axes
    /// to parent axes.
    pub fn rotation(&self) -> Matrix3<f64> {
        rpy_to_matrix(self.rpy)
    }

    /// The translation as a vector.
    pub fn translation(&self) -> Vector3<f64> {
        Vector3::from(self.xyz)
    }
}

/// `R = Rz(yaw) · Ry(pitch) · Rx(roll)`, the URDF (and ROS) roll-pitch-yaw convention.
pub fn rpy_to_matrix(rpy: [f64; 3]) -> Matrix3<f64> {
    // The same rotation as the base orientation's ZYX Euler angles (yaw, pitch, roll).
    super::euler::rotation_zyx(&Vector3::new(rpy[2], rpy[1], rpy[0]))
}

/// The six independent entries of a symmetric inertia tensor \[kg m²\].
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Inertia {
    /// `Ixx`.
    pub ixx: f64,
    /// `Ixy`.
    pub ixy: f64,
    /// `Ixz`.
    pub ixz: f64,
    /// `Iyy`.
    pub iyy: f64,
    /// `Iyz`.
    pub iyz: f64,
    /// `Izz`.
    pub izz: f64,
}

impl Inertia {
    /// The tensor as a symmetric matrix `[[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]]`.
    pub fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(
            self.ixx, self.ixy, self.ixz, self.ixy, self.iyy, self.iyz, self.ixz, self.iyz,
            self.izz,
        )
    }
}

/// A link's `<inertial>`: mass, CoM placement and inertia about the CoM.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Inertial {
    /// Mass \[kg\].
    pub mass: f64,
    /// CoM position (`xyz`) and the axes the tensor is expressed in (`rpy`), in the link frame.
    pub origin: Pose,
    /// Inertia about the CoM, in the axes of `origin`.
    pub inertia: Inertia,
}

/// A URDF `<link>`.
#[derive(Debug, Clone, PartialEq)]
pub struct UrdfLink {
    /// Link name.
    pub name: String,
    /// Mass properties; `None` for a massless link.
    pub inertial: Option<Inertial>,
}

/// The URDF joint types.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum JointType {
    /// Rotation about `axis`, limited.
    Revolute,
    /// Rotation about `axis`, unlimited.
    Continuous,
    /// Translation along `axis`.
    Prismatic,
    /// Rigid connection.
    Fixed,
    /// Six degrees of freedom.
    Floating,
    /// Planar motion perpendicular to `axis`.
    Planar,
}

impl JointType {
    fn parse(s: &str) -> Option<Self> {
        Some(match s {
            "revolute" => Self::Revolute,
            "continuous" => Self::Continuous,
            "prismatic" => Self::Prismatic,
            "fixed" => Self::Fixed,
            "floating" => Self::Floating,
            "planar" => Self::Planar,
            _ => return None,
        })
    }

    /// Whether the joint is a one-degree-of-freedom rotation (revolute or continuous).
    pub fn is_rotational(self) -> bool {
        matches!(self, Self::Revolute | Self::Continuous)
    }
}

/// A joint's `<limit>`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct JointLimit {
    /// Lower position limit \[rad or m\] (default 0).
    pub lower: f64,
    /// Upper position limit \[rad or m\] (default 0).
    pub upper: f64,
    /// Velocity limit \[rad/s or m/s\].
    pub velocity: f64,
    /// Effort limit \[N m or N\].
    pub effort: f64,
}

/// A URDF `<joint>`.
#[derive(Debug, Clone, PartialEq)]
pub struct UrdfJoint {
    /// Joint name.
    pub name: String,
    /// Joint type.
    pub joint_type: JointType,
    /// Parent link name.
    pub parent: String,
    /// Child link name.
    pub child: String,
    /// Placement of the child frame in the parent frame at zero joint position.
    pub origin: Pose,
    /// Joint axis in the child (joint) frame, as written (not normalised).
    pub axis: [f64; 3],
    /// Limits; `None` when absent (allowed for continuous, fixed, floating, planar).
    pub limit: Option<JointLimit>,
}

/// A parsed URDF: the robot name, its links and joints in file order, and the tree structure.
///
/// Links and joints are read-only once parsed, so the tree indices stay consistent; build a
/// modified robot with [`UrdfRobot::from_parts`].
#[derive(Debug, Clone)]
pub struct UrdfRobot {
    /// `<robot name>` (empty if absent).
    pub name: String,
    links: Vec<UrdfLink>,
    joints: Vec<UrdfJoint>,
    link_index: HashMap<String, usize>,
    joint_index: HashMap<String, usize>,
    /// (parent link, child link) of each joint.
    joint_links: Vec<(usize, usize)>,
    parent_joint: Vec<Option<usize>>,
    child_joints: Vec<Vec<usize>>,
    root: usize,
}

impl UrdfRobot {
    /// Parses URDF text and checks that the links form one tree.
    pub fn parse(xml: &str) -> Result<Self, UrdfError> {
        let doc = Document::parse(xml)?;
        let robot = doc.root_element();
        if !robot.has_tag_name("robot") {
            return Err(UrdfError::NotARobot {
                found: robot.tag_name().name().to_owned(),
            });
        }
        let line = |n: Node| doc.text_pos_at(n.range().start).row;

        let mut links = Vec::new();
        let mut joints = Vec::new();
        for node in robot.children().filter(Node::is_element) {
            if node.has_tag_name("link") {
                links.push(parse_link(node, line)?);
            } else if node.has_tag_name("joint") {
                joints.push(parse_joint(node, line)?);
            }
        }
        Self::from_parts(
            robot.attribute("name").unwrap_or("").to_owned(),
            links,
            joints,
        )
    }

    /// Reads and parses a URDF file.
    pub fn from_file(path: impl AsRef<Path>) -> Result<Self, UrdfError> {
        let path = path.as_ref();
        let xml = std::fs::read_to_string(path).map_err(|source| UrdfError::Io {
            path: path.to_owned(),
            source,
        })?;
        Self::parse(&xml)
    }

    /// Builds the tree from links and joints (checks names, parents, single root, no cycle,
    /// and the physical sense of masses, inertias, limits and axes; see the module docs).
    pub fn from_parts(
        name: String,
        links: Vec<UrdfLink>,
        joints: Vec<UrdfJoint>,
    ) -> Result<Self, UrdfError> {
        for l in &links {
            if let Some(inertial) = &l.inertial {
                check_inertial(&l.name, inertial, None)?;
            }
        }
        for j in &joints {
            check_joint(j, None)?;
        }
        let mut link_index = HashMap::with_capacity(links.len());
        for (i, l) in links.iter().enumerate() {
            if link_index.insert(l.name.clone(), i).is_some() {
                return Err(UrdfError::DuplicateLink(l.name.clone()));
            }
        }
        let mut joint_index = HashMap::with_capacity(joints.len());
        let mut parent_joint: Vec<Option<usize>> = vec![None; links.len()];
        let mut child_joints = vec![Vec::new(); links.len()];
        let mut joint_links = Vec::with_capacity(joints.len());
        for (j, joint) in joints.iter().enumerate() {
            if joint_index.insert(joint.name.clone(), j).is_some() {
                return Err(UrdfError::DuplicateJoint(joint.name.clone()));
            }
            let find = |link: &str| {
                link_index
                    .get(link)
                    .copied()
                    .ok_or_else(|| UrdfError::UnknownLink {
                        joint: joint.name.clone(),
                        link: link.to_owned(),
                    })
            };
            let (p, c) = (find(&joint.parent)?, find(&joint.child)?);
            if let Some(first) = parent_joint[c] {
                return Err(UrdfError::MultipleParents {
                    link: joint.child.clone(),
                    first: joints[first].name.clone(),
                    second: joint.name.clone(),
                });
            }
            parent_joint[c] = Some(j);
            child_joints[p].push(j);
            joint_links.push((p, c));
        }
        let roots: Vec<usize> = (0..links.len())
            .filter(|&l| parent_joint[l].is_none())
            .collect();
        // Count links reachable from the first root; with one parent per link, a link that is
        // not reachable sits on a cycle (or under another root).
        let mut reached = 0;
        if let Some(&root) = roots.first() {
            let mut stack = vec![root];
            while let Some(l) = stack.pop() {
                reached += 1;
                stack.extend(child_joints[l].iter().map(|&j| joint_links[j].1));
            }
        }
        if roots.len() != 1 || reached != links.len() {
            return Err(UrdfError::NotATree {
                roots: roots.iter().map(|&l| links[l].name.clone()).collect(),
                unreachable: links.len() - reached,
            });
        }
        Ok(Self {
            name,
            root: roots[0],
            links,
            joints,
            link_index,
            joint_index,
            joint_links,
            parent_joint,
            child_joints,
        })
    }

    /// Links, in file order.
    pub fn links(&self) -> &[UrdfLink] {
        &self.links
    }

    /// Joints, in file order.
    pub fn joints(&self) -> &[UrdfJoint] {
        &self.joints
    }

    /// Index of a link in [`UrdfRobot::links`].
    pub fn link_index(&self, name: &str) -> Option<usize> {
        self.link_index.get(name).copied()
    }

    /// Index of a joint in [`UrdfRobot::joints`].
    pub fn joint_index(&self, name: &str) -> Option<usize> {
        self.joint_index.get(name).copied()
    }

    /// A link by name.
    pub fn link(&self, name: &str) -> Option<&UrdfLink> {
        self.link_index(name).map(|i| &self.links[i])
    }

    /// A joint by name.
    pub fn joint(&self, name: &str) -> Option<&UrdfJoint> {
        self.joint_index(name).map(|i| &self.joints[i])
    }

    /// Index of the joint whose child is link `link` (`None` for the root).
    ///
    /// Like the other index accessors, panics if the index is out of range.
    pub fn parent_joint(&self, link: usize) -> Option<usize> {
        self.parent_joint[link]
    }

    /// Indices of the joints whose parent is link `link`.
    pub fn child_joints(&self, link: usize) -> &[usize] {
        &self.child_joints[link]
    }

    /// Index of the parent link of joint `joint`.
    pub fn joint_parent_link(&self, joint: usize) -> usize {
        self.joint_links[joint].0
    }

    /// Index of the child link of joint `joint`.
    pub fn joint_child_link(&self, joint: usize) -> usize {
        self.joint_links[joint].1
    }

    /// Index of the root link (the only link without a parent joint).
    pub fn root(&self) -> usize {
        self.root
    }

    /// Index of the link a floating base most likely is: the root, or, when the root is a
    /// `world`-style link whose only joint is floating, the link below that joint. A guess for
    /// a robot's base link when none is named (links fixed to it fold into the same body).
    pub fn floating_base(&self) -> usize {
        match self.child_joints[self.root].as_slice() {
            [j] if self.joints[*j].joint_type == JointType::Floating => self.joint_links[*j].1,
            _ => self.root,
        }
    }
}

fn required<'a>(
    node: Node<'a, '_>,
    element: &'static str,
    attribute: &'static str,
    context: &str,
    line: impl Fn(Node) -> u32,
) -> Result<&'a str, UrdfError> {
    node.attribute(attribute)
        .ok_or_else(|| UrdfError::MissingAttribute {
            element,
            attribute,
            context: context.to_owned(),
            line: line(node),
        })
}

fn numbers<const N: usize>(
    node: Node,
    element: &'static str,
    attribute: &'static str,
    text: &str,
    context: &str,
    line: impl Fn(Node) -> u32,
) -> Result<[f64; N], UrdfError> {
    let bad = || UrdfError::BadNumber {
        element,
        attribute,
        value: text.to_owned(),
        expected: N,
        context: context.to_owned(),
        line: line(node),
    };
    let mut out = [0.0; N];
    let mut it = text.split_whitespace();
    for v in &mut out {
        *v = it
            .next()
            .and_then(|s| s.parse::<f64>().ok())
            .filter(|x| x.is_finite())
            .ok_or_else(bad)?;
    }
    if it.next().is_some() {
        return Err(bad());
    }
    Ok(out)
}

/// A required single-number attribute.
fn number(
    node: Node,
    element: &'static str,
    attribute: &'static str,
    context: &str,
    line: impl Fn(Node) -> u32 + Copy,
) -> Result<f64, UrdfError> {
    let text = required(node, element, attribute, context, line)?;
    Ok(numbers::<1>(node, element, attribute, text, context, line)?[0])
}

/// An optional single-number attribute with a default.
fn number_or(
    node: Node,
    element: &'static str,
    attribute: &'static str,
    default: f64,
    context: &str,
    line: impl Fn(Node) -> u32 + Copy,
) -> Result<f64, UrdfError> {
    match node.attribute(attribute) {
        Some(text) => Ok(numbers::<1>(node, element, attribute, text, context, line)?[0]),
        None => Ok(default),
    }
}

fn child<'a, 'i>(node: Node<'a, 'i>, tag: &str) -> Option<Node<'a, 'i>> {
    node.children().find(|c| c.has_tag_name(tag))
}

fn parse_origin(
    parent: Node,
    context: &str,
    line: impl Fn(Node) -> u32 + Copy,
) -> Result<Pose, UrdfError> {
    let Some(o) = child(parent, "origin") else {
        return Ok(Pose::default());
    };
    let triple = |attribute: &'static str| match o.attribute(attribute) {
        Some(text) => numbers::<3>(o, "origin", attribute, text, context, line),
        None => Ok([0.0; 3]),
    };
    Ok(Pose {
        xyz: triple("xyz")?,
        rpy: triple("rpy")?,
    })
}

fn parse_link(node: Node, line: impl Fn(Node) -> u32 + Copy) -> Result<UrdfLink, UrdfError> {
    let name = required(node, "link", "name", "", line)?.to_owned();
    let inertial = match child(node, "inertial") {
        None => None,
        Some(inr) => {
            let missing = |element| UrdfError::MissingElement {
                parent: "inertial",
                name: name.clone(),
                element,
                line: line(inr),
            };
            let mass_node = child(inr, "mass").ok_or_else(|| missing("mass"))?;
            let i = child(inr, "inertia").ok_or_else(|| missing("inertia"))?;
            let entry = |a| number(i, "inertia", a, &name, line);
            let inertial = Inertial {
                mass: number(mass_node, "mass", "value", &name, line)?,
                origin: parse_origin(inr, &name, line)?,
                inertia: Inertia {
                    ixx: entry("ixx")?,
                    ixy: entry("ixy")?,
                    ixz: entry("ixz")?,
                    iyy: entry("iyy")?,
                    iyz: entry("iyz")?,
                    izz: entry("izz")?,
                },
            };
            check_inertial(&name, &inertial, Some((line(mass_node), line(i))))?;
            Some(inertial)
        }
    };
    Ok(UrdfLink { name, inertial })
}

fn parse_joint(node: Node, line: impl Fn(Node) -> u32 + Copy) -> Result<UrdfJoint, UrdfError> {
    let name = required(node, "joint", "name", "", line)?.to_owned();
    let type_text = required(node, "joint", "type", &name, line)?;
    let joint_type = JointType::parse(type_text).ok_or_else(|| UrdfError::UnknownJointType {
        joint: name.clone(),
        found: type_text.to_owned(),
        line: line(node),
    })?;
    let link_ref = |element: &'static str| -> Result<String, UrdfError> {
        let n = child(node, element).ok_or_else(|| UrdfError::MissingElement {
            parent: "joint",
            name: name.clone(),
            element,
            line: line(node),
        })?;
        Ok(required(n, element, "link", &name, line)?.to_owned())
    };
    let parent = link_ref("parent")?;
    let child_link = link_ref("child")?;
    let origin = parse_origin(node, &name, line)?;
    let axis = match child(node, "axis").and_then(|a| a.attribute("xyz").map(|t| (a, t))) {
        Some((a, text)) => numbers::<3>(a, "axis", "xyz", text, &name, line)?,
        None => [1.0, 0.0, 0.0],
    };
    let limit_node = child(node, "limit");
    let limit = match limit_node {
        None => None,
        Some(l) => Some(JointLimit {
            lower: number_or(l, "limit", "lower", 0.0, &name, line)?,
            upper: number_or(l, "limit", "upper", 0.0, &name, line)?,
            velocity: number(l, "limit", "velocity", &name, line)?,
            effort: number(l, "limit", "effort", &name, line)?,
        }),
    };
    if limit.is_none() && matches!(joint_type, JointType::Revolute | JointType::Prismatic) {
        return Err(UrdfError::MissingLimit {
            joint: name,
            joint_type,
            line: line(node),
        });
    }
    let joint = UrdfJoint {
        name,
        joint_type,
        parent,
        child: child_link,
        origin,
        axis,
        limit,
    };
    let limit_line = limit_node.map_or(line(node), line);
    check_joint(&joint, Some((line(node), limit_line)))?;
    Ok(joint)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wrap(body: &str) -> String {
        format!("<robot name=\"t\">{body}</robot>")
    }

    #[test]
    fn parses_hyq() {
        let r = UrdfRobot::parse(HYQ_URDF).unwrap();
        assert_eq!(r.name, "hyq");
        assert_eq!(r.links().len(), 19);
        assert_eq!(r.joints().len(), 18);
        assert_eq!(r.links()[r.root()].name, "base_link");
        let j = r.joint("lf_haa_joint").unwrap();
        assert_eq!(j.joint_type, JointType::Revolute);
        assert_eq!(j.origin.xyz, [0.3735, 0.207, 0.0]);
        assert_eq!(j.limit.unwrap().effort, 150.0);
        let hip = r.link("lf_hipassembly").unwrap().inertial.unwrap();
        assert_eq!(hip.origin.xyz, [0.04263, 0.0, 0.16931]);
        assert_eq!(hip.mass, 2.93);
    }

    #[test]
    fn floating_base_skips_a_world_link() {
        let r = UrdfRobot::parse(HYQ_URDF).unwrap();
        assert_eq!(r.links()[r.floating_base()].name, "base_link");
        let world = wrap(
            "<link name=\"world\"/><link name=\"body\"/><link name=\"leg\"/>\
             <joint name=\"w\" type=\"floating\"><parent link=\"world\"/>\
             <child link=\"body\"/></joint>\
             <joint name=\"j\" type=\"fixed\"><parent link=\"body\"/>\
             <child link=\"leg\"/></joint>",
        );
        let r = UrdfRobot::parse(&world).unwrap();
        assert_eq!(r.links()[r.root()].name, "world");
        assert_eq!(r.links()[r.floating_base()].name, "body");
    }

    #[test]
    fn rpy_is_z_y_x() {
        let (r, p, y) = (0.3, -0.7, 1.1);
        let expected = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), y)
            * nalgebra::Rotation3::from_axis_angle(&Vector3::y_axis(), p)
            * nalgebra::Rotation3::from_axis_angle(&Vector3::x_axis(), r);
        assert!((rpy_to_matrix([r, p, y]) - expected.matrix()).norm() < 1e-15);
    }

    fn inertial(mass: &str, inertia: [&str; 6]) -> String {
        format!(
            "<link name=\"body\">\n<inertial>\n<mass value=\"{mass}\"/>\n<inertia ixx=\"{}\" \
             ixy=\"{}\" ixz=\"{}\" iyy=\"{}\" iyz=\"{}\" izz=\"{}\"/>\n</inertial>\n</link>",
            inertia[0], inertia[1], inertia[2], inertia[3], inertia[4], inertia[5]
        )
    }

    fn revolute(limit: &str, axis: &str) -> String {
        format!(
            "<link name=\"a\"/><link name=\"b\"/>\n<joint name=\"knee\" type=\"revolute\">\
             <parent link=\"a\"/><child link=\"b\"/><axis xyz=\"{axis}\"/>\n<limit {limit}/>\
             </joint>"
        )
    }

    /// URDF bodies (inside `<robot>`, which starts on line 1) and the exact error message.
    fn physically_invalid() -> Vec<(String, String)> {
        let unit = ["1", "0", "0", "1", "0", "1"];
        let mass = |m: &str| {
            (
                inertial(m, unit),
                format!("line 3: link `body` has mass {m} kg; a mass must be in (0, 1e6] kg"),
            )
        };
        vec![
            mass("-1e0"),
            mass("0e0"),
            mass("1e300"),
            (
                inertial("1", ["1", "0", "0", "-1", "0", "1"]),
                "line 4: link `body` has an inertia tensor with principal moments [-1e0, 1e0, \
                 1e0] kg m²; they must be ≥ 0 (positive semi-definite) and ≤ 1e6"
                    .into(),
            ),
            (
                inertial("1", ["1", "2", "0", "1", "0", "1"]),
                "line 4: link `body` has an inertia tensor with principal moments [-1e0, 1e0, \
                 3e0] kg m²; they must be ≥ 0 (positive semi-definite) and ≤ 1e6"
                    .into(),
            ),
            (
                inertial("1", ["1e7", "0", "0", "1", "0", "1"]),
                "line 4: link `body` has an inertia tensor with principal moments [1e0, 1e0, \
                 1e7] kg m²; they must be ≥ 0 (positive semi-definite) and ≤ 1e6"
                    .into(),
            ),
            (
                revolute(
                    "lower=\"1\" upper=\"-1\" effort=\"1\" velocity=\"1\"",
                    "0 1 0",
                ),
                "line 3: joint `knee` <limit>: lower 1 > upper -1".into(),
            ),
            (
                revolute("effort=\"1\" velocity=\"-2\"", "0 1 0"),
                "line 3: joint `knee` <limit>: velocity -2 < 0".into(),
            ),
            (
                revolute("effort=\"-3\" velocity=\"2\"", "0 1 0"),
                "line 3: joint `knee` <limit>: effort -3 < 0".into(),
            ),
            (
                revolute("effort=\"3\" velocity=\"2\"", "0 0 0"),
                "line 2: joint `knee` has the zero vector as its axis".into(),
            ),
        ]
    }

    #[test]
    fn from_parts_checks_physics_too() {
        let r = UrdfRobot::parse(HYQ_URDF).unwrap();
        let mut links = r.links().to_vec();
        let heavy = links.iter().position(|l| l.inertial.is_some()).unwrap();
        links[heavy].inertial.as_mut().unwrap().mass = f64::NAN;
        let e = UrdfRobot::from_parts("x".into(), links, r.joints().to_vec()).unwrap_err();
        assert!(matches!(e, UrdfError::Mass { line: None, .. }), "{e}");
        assert!(e.to_string().starts_with("link `"), "{e}");
        let mut joints = r.joints().to_vec();
        let limited = joints.iter().position(|j| j.limit.is_some()).unwrap();
        joints[limited].limit.as_mut().unwrap().lower = 10.0;
        let e = UrdfRobot::from_parts("x".into(), r.links().to_vec(), joints).unwrap_err();
        assert!(matches!(e, UrdfError::Limit { .. }), "{e}");
    }

    #[test]
    fn typed_errors() {
        type Check = fn(&UrdfError) -> bool;
        let cases: [(&str, Check); 8] = [
            ("<link/>", |e| {
                matches!(
                    e,
                    UrdfError::MissingAttribute {
                        attribute: "name",
                        ..
                    }
                )
            }),
            (
                "<link name=\"a\"><inertial><mass value=\"x\"/><inertia ixx=\"1\" ixy=\"0\" \
                 ixz=\"0\" iyy=\"1\" iyz=\"0\" izz=\"1\"/></inertial></link>",
                |e| {
                    matches!(
                        e,
                        UrdfError::BadNumber {
                            attribute: "value",
                            ..
                        }
                    )
                },
            ),
            (
                "<link name=\"a\"><inertial><mass value=\"1\"/></inertial></link>",
                |e| {
                    matches!(
                        e,
                        UrdfError::MissingElement {
                            element: "inertia",
                            ..
                        }
                    )
                },
            ),
            (
                "<link name=\"a\"/><joint name=\"j\" type=\"fixed\"><parent link=\"a\"/>\
                 <child link=\"b\"/></joint>",
                |e| matches!(e, UrdfError::UnknownLink { .. }),
            ),
            (
                "<link name=\"a\"/><link name=\"b\"/><joint name=\"j\" type=\"revolute\">\
                 <parent link=\"a\"/><child link=\"b\"/></joint>",
                |e| matches!(e, UrdfError::MissingLimit { .. }),
            ),
            (
                "<link name=\"a\"/><link name=\"b\"/><joint name=\"j\" type=\"hinge\">\
                 <parent link=\"a\"/><child link=\"b\"/></joint>",
                |e| matches!(e, UrdfError::UnknownJointType { .. }),
            ),
            (
                "<link name=\"a\"/><link name=\"b\"/><joint name=\"j\" type=\"fixed\">\
                 <origin xyz=\"1 2\"/><parent link=\"a\"/><child link=\"b\"/></joint>",
                |e| matches!(e, UrdfError::BadNumber { expected: 3, .. }),
            ),
            ("<link name=\"a\"/><link name=\"b\"/>", |e| {
                matches!(e, UrdfError::NotATree { .. })
            }),
        ];
        for (body, is_expected) in cases {
            let err = UrdfRobot::parse(&wrap(body)).unwrap_err();
            assert!(is_expected(&err), "{body}: got {err}");
        }
        for (body, message) in physically_invalid() {
            let err = UrdfRobot::parse(&wrap(&body)).unwrap_err().to_string();
            assert_eq!(err, message, "{body}");
        }
        assert!(matches!(
            UrdfRobot::parse("<robo/>"),
            Err(UrdfError::NotARobot { .. })
        ));
        assert!(matches!(UrdfRobot::parse("<robot"), Err(UrdfError::Xml(_))));
    }
}
