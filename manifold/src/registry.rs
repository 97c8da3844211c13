//! The registry of manifold kinds: the one list a new kind is added to.
//!
//! Each line names a kind's [`Kind`] type, the variant it gets in [`Component`], and the variant
//! and types of its points and tangents. `component_kinds!` (below) turns the list into the
//! run-time enums [`Component`], [`ComponentPoint`], [`ComponentTangent`], their
//! [`Manifold`] implementation, and the name-based lookups the wire and the Python extension
//! use ([`Component::from_named`], [`ComponentPoint::from_named_values`]). Nothing outside this
//! crate matches on the list to work with a kind; code that treats one kind specially (SPD's
//! Cholesky baseline, a dashboard drawing of quaternions) matches its variant and has a
//! fallback for the others.

use crate::kind::Kind;
use crate::{Euclidean, Manifold, ManifoldError, Spd, SpdMatrix, Sphere, Sphere3, UnitQuat, UnitVector};
use nalgebra::{DMatrix, DVector, Vector4};
use rand::RngCore;
use serde::{Deserialize, Serialize};

macro_rules! component_kinds {
    ($(
        $(#[$doc:meta])*
        $variant:ident($ty:ty), point $pvariant:ident($pty:ty), tangent $tty:ty;
    )+) => {
        /// One factor of a product manifold: any registered kind ([`crate::registry`]).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
        #[serde(rename_all = "snake_case")]
        pub enum Component {
            $( $(#[$doc])* $variant($ty), )+
        }

        /// A point of one [`Component`].
        #[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
        #[serde(rename_all = "snake_case")]
        pub enum ComponentPoint {
            $( #[doc = concat!("A point of [`", stringify!($ty), "`].")] $pvariant($pty), )+
        }

        /// A tangent vector of one [`Component`] (ambient, as its manifold's `Tangent`).
        #[derive(Debug, Clone, PartialEq)]
        pub enum ComponentTangent {
            $( #[doc = concat!("A tangent vector of [`", stringify!($ty), "`].")] $pvariant($tty), )+
        }

        $(
            impl From<$ty> for Component {
                fn from(m: $ty) -> Self {
                    Component::$variant(m)
                }
            }
        )+

        /// The registered kinds' wire names, in registry order.
        pub const KIND_NAMES: &[&str] = &[$( <$ty as Kind>::NAME, )+];

        /// Each registered kind's name and what its parameters are ([`Kind::PARAMS`]).
        pub const KIND_PARAMS: &[(&str, &str)] = &[$( (<$ty as Kind>::NAME, <$ty as Kind>::PARAMS), )+];

        impl Component {
            /// The component of kind `name` with the wire parameters `params` (the size limits of
            /// a session apply).
            ///
            /// # Errors
            ///
            /// [`ManifoldError::UnknownKind`] for a name no kind has, or the kind's
            /// [`ManifoldError::InvalidParams`].
            pub fn from_named(name: &str, params: &[u32]) -> Result<Self, ManifoldError> {
                match name {
                    $( <$ty as Kind>::NAME => <$ty as Kind>::from_params(params).map(Component::$variant), )+
                    _ => Err(unknown_kind(name)),
                }
            }

            /// The kind's wire name ([`Kind::NAME`]).
            #[must_use]
            pub fn name(&self) -> &'static str {
                match self { $( Component::$variant(_) => <$ty as Kind>::NAME, )+ }
            }

            /// The wire parameters ([`Kind::params`]).
            #[must_use]
            pub fn params(&self) -> Vec<u32> {
                match self { $( Component::$variant(m) => m.params(), )+ }
            }

            /// The kind of point this component takes, for error messages.
            #[must_use]
            pub fn point_kind(&self) -> &'static str {
                match self { $( Component::$variant(_) => <$ty as Kind>::POINT_KIND, )+ }
            }

            /// The kind of tangent vector, for error messages.
            #[must_use]
            pub fn tangent_kind(&self) -> &'static str {
                match self { $( Component::$variant(_) => <$ty as Kind>::TANGENT_KIND, )+ }
            }

            /// The natural origin ([`Kind::origin`]).
            #[must_use]
            pub fn origin(&self) -> ComponentPoint {
                match self { $( Component::$variant(m) => ComponentPoint::$pvariant(m.origin()), )+ }
            }

            /// The shape of a point's flat values ([`Kind::point_shape`]).
            #[must_use]
            pub fn point_shape(&self) -> Vec<usize> {
                match self { $( Component::$variant(m) => m.point_shape(), )+ }
            }

            /// How many flat values a point has.
            #[must_use]
            pub fn point_len(&self) -> usize {
                self.point_shape().iter().product()
            }

            /// A point of this component from its flat values, checked (finite, unit, SPD, …)
            /// and sized to the component.
            ///
            /// # Errors
            ///
            /// The kind's [`ManifoldError`], or a size that is not this component's.
            pub fn point_from_values(&self, values: &[f64]) -> Result<ComponentPoint, ManifoldError> {
                crate::error::ensure_len(self.point_kind(), self.point_len(), values.len())?;
                let p = match self {
                    $( Component::$variant(_) => <$ty as Kind>::point_from_values(values).map(ComponentPoint::$pvariant)?, )+
                };
                self.check_point(&p)?;
                Ok(p)
            }

            /// Checks that `p` is a point of this component (kind and size).
            pub fn check_point(&self, p: &ComponentPoint) -> Result<(), ManifoldError> {
                match (self, p) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(x)) => Kind::check_point(m, x), )+
                    #[allow(unreachable_patterns)]
                    _ => Err(mismatch(self.point_kind(), p.kind())),
                }
            }

            /// Checks that a tangent has this component's kind and size.
            fn check_tangent_size(&self, v: &ComponentTangent) -> Result<(), ManifoldError> {
                let ok = match (self, v) {
                    $( (Component::$variant(m), ComponentTangent::$pvariant(t)) => m.tangent_fits(t), )+
                    #[allow(unreachable_patterns)]
                    _ => false,
                };
                if ok { Ok(()) } else { Err(mismatch(self.tangent_kind(), v.kind())) }
            }

            /// The instances the law suite checks for every registered kind
            /// ([`Kind::law_instances`]), with their tangent scales.
            #[must_use]
            pub fn law_instances() -> Vec<(Component, f64)> {
                let mut all = Vec::new();
                $( all.extend(<$ty as Kind>::law_instances().into_iter().map(|(m, s)| (Component::$variant(m), s))); )+
                all
            }

            /// Whether the learner's values are the point ([`Kind::is_vector_space`]).
            #[must_use]
            pub fn is_vector_space(&self) -> bool {
                match self { $( Component::$variant(m) => m.is_vector_space(), )+ }
            }

            /// Whether the kind is a Lie group with the translated local maps ([`Kind::LIE_GROUP`]).
            #[must_use]
            pub fn is_lie_group(&self) -> bool {
                match self { $( Component::$variant(_) => <$ty as Kind>::LIE_GROUP, )+ }
            }

            /// The flat-value count of the normalisation baseline, if the kind has one
            /// ([`Kind::normalized`]).
            #[must_use]
            pub fn normalized_len(&self) -> Option<usize> {
                let o = self.origin();
                let zeros = vec![0.0; self.point_len()];
                self.normalized(&o, &zeros).map(|_| self.point_len())
            }

            /// The normalisation baseline `π(P + x)` ([`Kind::normalized`]); `None` when the
            /// kind has none or `centre` is of another kind.
            #[must_use]
            pub fn normalized(&self, centre: &ComponentPoint, x: &[f64]) -> Option<Result<ComponentPoint, ManifoldError>> {
                match (self, centre) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(c)) =>
                        m.normalized(c, x).map(|r| r.map(ComponentPoint::$pvariant)), )+
                    #[allow(unreachable_patterns)]
                    _ => None,
                }
            }

            /// The representative of `p` near `reference` ([`Kind::near`]).
            #[must_use]
            pub fn near(&self, p: ComponentPoint, reference: &ComponentPoint) -> ComponentPoint {
                match (self, p, reference) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(x), ComponentPoint::$pvariant(r)) =>
                        ComponentPoint::$pvariant(m.near(x, r)), )+
                    #[allow(unreachable_patterns)]
                    (_, p, _) => p,
                }
            }

            /// The body-frame step `L · Exp(c)` ([`Kind::left_translated_exp`]); `None` for
            /// kinds that are not Lie groups or points of another kind.
            #[must_use]
            pub fn left_translated_exp(&self, l: &ComponentPoint, c: &[f64]) -> Option<Result<ComponentPoint, ManifoldError>> {
                match (self, l) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(l)) =>
                        m.left_translated_exp(l, c).map(|r| r.map(ComponentPoint::$pvariant)), )+
                    #[allow(unreachable_patterns)]
                    _ => None,
                }
            }

            /// The space-frame step `Exp(Ad_P c) · L` ([`Kind::right_translated_exp`]).
            #[must_use]
            pub fn right_translated_exp(
                &self,
                p: &ComponentPoint,
                l: &ComponentPoint,
                c: &[f64],
            ) -> Option<Result<ComponentPoint, ManifoldError>> {
                match (self, p, l) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(p), ComponentPoint::$pvariant(l)) =>
                        m.right_translated_exp(p, l, c).map(|r| r.map(ComponentPoint::$pvariant)), )+
                    #[allow(unreachable_patterns)]
                    _ => None,
                }
            }

            /// `Log(L⁻¹ · t)` ([`Kind::left_translated_log`]).
            #[must_use]
            pub fn left_translated_log(&self, l: &ComponentPoint, t: &ComponentPoint) -> Option<Result<DVector<f64>, ManifoldError>> {
                match (self, l, t) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(l), ComponentPoint::$pvariant(t)) =>
                        m.left_translated_log(l, t), )+
                    #[allow(unreachable_patterns)]
                    _ => None,
                }
            }

            /// `Ad_{P⁻¹} Log(t · L⁻¹)` ([`Kind::right_translated_log`]).
            #[must_use]
            pub fn right_translated_log(
                &self,
                p: &ComponentPoint,
                l: &ComponentPoint,
                t: &ComponentPoint,
            ) -> Option<Result<DVector<f64>, ManifoldError>> {
                match (self, p, l, t) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(p), ComponentPoint::$pvariant(l), ComponentPoint::$pvariant(t)) =>
                        m.right_translated_log(p, l, t), )+
                    #[allow(unreachable_patterns)]
                    _ => None,
                }
            }
        }

        impl ComponentPoint {
            /// The kind of value, for error messages.
            #[must_use]
            pub fn kind(&self) -> &'static str {
                match self { $( ComponentPoint::$pvariant(_) => <$ty as Kind>::POINT_KIND, )+ }
            }

            /// The wire name of the point's manifold kind.
            #[must_use]
            pub fn manifold_name(&self) -> &'static str {
                match self { $( ComponentPoint::$pvariant(_) => <$ty as Kind>::NAME, )+ }
            }

            /// The component the point belongs to, read from its size ([`Kind::of_point`]).
            #[must_use]
            pub fn component(&self) -> Component {
                match self { $( ComponentPoint::$pvariant(p) => Component::$variant(<$ty as Kind>::of_point(p)), )+ }
            }

            /// The shape of the point's flat values ([`Kind::point_shape`] of its instance).
            #[must_use]
            pub fn shape(&self) -> Vec<usize> {
                match self { $( ComponentPoint::$pvariant(p) => <$ty as Kind>::of_point(p).point_shape(), )+ }
            }

            /// Appends the point's flat values to `out` ([`Kind::write_values`]).
            pub fn write_values(&self, out: &mut Vec<f64>) {
                match self { $( ComponentPoint::$pvariant(p) => <$ty as Kind>::write_values(p, out), )+ }
            }

            /// The point's flat values.
            #[must_use]
            pub fn values(&self) -> Vec<f64> {
                let mut out = Vec::new();
                self.write_values(&mut out);
                out
            }

            /// A point of kind `name` from its flat values, its size read from their count
            /// (at most the kind's [`Kind::MAX_VALUES`]).
            ///
            /// # Errors
            ///
            /// [`ManifoldError::UnknownKind`], or the kind's point error.
            pub fn from_named_values(name: &str, values: &[f64]) -> Result<Self, ManifoldError> {
                match name {
                    $( <$ty as Kind>::NAME => <$ty as Kind>::point_from_values(values).map(ComponentPoint::$pvariant), )+
                    _ => Err(unknown_kind(name)),
                }
            }

            /// The distance a *task* measures between two points of the same kind and size
            /// ([`Kind::task_distance`]: the rotation angle on S³, the affine-invariant distance on
            /// SPD(d), the Euclidean distance on Rⁿ), or `None` for points of different kinds or
            /// sizes. Rewards `exp(−d)` and tracking errors use it.
            #[must_use]
            pub fn task_distance(&self, other: &ComponentPoint) -> Option<f64> {
                match (self, other) {
                    $( (ComponentPoint::$pvariant(a), ComponentPoint::$pvariant(b)) => {
                        let m = <$ty as Kind>::of_point(a);
                        Kind::check_point(&m, b).ok().map(|()| m.task_distance(a, b))
                    } )+
                    #[allow(unreachable_patterns)]
                    _ => None,
                }
            }
        }

        impl ComponentTangent {
            fn kind(&self) -> &'static str {
                match self { $( ComponentTangent::$pvariant(_) => <$ty as Kind>::TANGENT_KIND, )+ }
            }
        }

        impl Manifold for Component {
            type Point = ComponentPoint;
            type Tangent = ComponentTangent;

            fn dim(&self) -> usize {
                match self { $( Component::$variant(m) => m.dim(), )+ }
            }

            fn exp(&self, base: &ComponentPoint, v: &ComponentTangent) -> Result<ComponentPoint, ManifoldError> {
                self.check_point(base)?;
                self.check_tangent_size(v)?;
                match (self, base, v) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(b), ComponentTangent::$pvariant(v)) =>
                        m.exp(b, v).map(ComponentPoint::$pvariant), )+
                    #[allow(unreachable_patterns)]
                    _ => Err(mismatch(self.tangent_kind(), v.kind())),
                }
            }

            fn log(&self, base: &ComponentPoint, y: &ComponentPoint) -> Result<ComponentTangent, ManifoldError> {
                self.check_point(base)?;
                self.check_point(y)?;
                match (self, base, y) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(b), ComponentPoint::$pvariant(y)) =>
                        m.log(b, y).map(ComponentTangent::$pvariant), )+
                    #[allow(unreachable_patterns)]
                    _ => Err(mismatch(self.point_kind(), y.kind())),
                }
            }

            fn dist(&self, x: &ComponentPoint, y: &ComponentPoint) -> f64 {
                if self.check_point(x).is_err() || self.check_point(y).is_err() {
                    return f64::NAN;
                }
                match (self, x, y) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(x), ComponentPoint::$pvariant(y)) => m.dist(x, y), )+
                    #[allow(unreachable_patterns)]
                    _ => f64::NAN,
                }
            }

            fn transport(
                &self,
                from: &ComponentPoint,
                to: &ComponentPoint,
                v: &ComponentTangent,
            ) -> Result<ComponentTangent, ManifoldError> {
                self.check_point(from)?;
                self.check_point(to)?;
                self.check_tangent_size(v)?;
                match (self, from, to, v) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(a), ComponentPoint::$pvariant(b), ComponentTangent::$pvariant(v)) =>
                        m.transport(a, b, v).map(ComponentTangent::$pvariant), )+
                    #[allow(unreachable_patterns)]
                    _ => Err(mismatch(self.tangent_kind(), v.kind())),
                }
            }

            fn exp_transported_coords(
                &self,
                from: &ComponentPoint,
                to: &ComponentPoint,
                coords: &[f64],
            ) -> Result<ComponentPoint, ManifoldError> {
                self.check_point(from)?;
                self.check_point(to)?;
                match (self, from, to) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(a), ComponentPoint::$pvariant(b)) =>
                        m.exp_transported_coords(a, b, coords).map(ComponentPoint::$pvariant), )+
                    #[allow(unreachable_patterns)]
                    _ => Err(mismatch(self.point_kind(), from.kind())),
                }
            }

            fn inner(&self, base: &ComponentPoint, u: &ComponentTangent, v: &ComponentTangent) -> f64 {
                match (self, base, u, v) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(b), ComponentTangent::$pvariant(u), ComponentTangent::$pvariant(v)) =>
                        m.inner(b, u, v), )+
                    #[allow(unreachable_patterns)]
                    _ => f64::NAN,
                }
            }

            fn write_coords(&self, base: &ComponentPoint, v: &ComponentTangent, out: &mut [f64]) {
                match (self, base, v) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(b), ComponentTangent::$pvariant(v)) =>
                        m.write_coords(b, v, out), )+
                    #[allow(unreachable_patterns)]
                    _ => out.fill(f64::NAN),
                }
            }

            fn from_coords(&self, base: &ComponentPoint, coords: &[f64]) -> Result<ComponentTangent, ManifoldError> {
                match (self, base) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(b)) =>
                        m.from_coords(b, coords).map(ComponentTangent::$pvariant), )+
                    #[allow(unreachable_patterns)]
                    _ => Err(mismatch(self.point_kind(), base.kind())),
                }
            }

            fn validate_point(&self, p: &ComponentPoint) -> Result<(), ManifoldError> {
                match (self, p) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(x)) => m.validate_point(x), )+
                    #[allow(unreachable_patterns)]
                    _ => Err(mismatch(self.point_kind(), p.kind())),
                }
            }

            fn tangent_residual(&self, base: &ComponentPoint, v: &ComponentTangent) -> f64 {
                match (self, base, v) {
                    $( (Component::$variant(m), ComponentPoint::$pvariant(b), ComponentTangent::$pvariant(v)) =>
                        m.tangent_residual(b, v), )+
                    #[allow(unreachable_patterns)]
                    _ => f64::INFINITY,
                }
            }

            fn injectivity_radius(&self) -> f64 {
                match self { $( Component::$variant(m) => m.injectivity_radius(), )+ }
            }

            fn random_point(&self, rng: &mut dyn RngCore) -> ComponentPoint {
                match self { $( Component::$variant(m) => ComponentPoint::$pvariant(m.random_point(rng)), )+ }
            }
        }
    };
}

fn mismatch(expected: &'static str, got: &'static str) -> ManifoldError {
    ManifoldError::ComponentMismatch { index: 0, expected, got }
}

fn unknown_kind(name: &str) -> ManifoldError {
    // Bounded: a name on the wire can be long; the message keeps its first 64 characters.
    ManifoldError::UnknownKind { name: name.chars().take(64).collect(), registered: KIND_NAMES.join(", ") }
}

// The registry. A new kind: its folder (`src/<kind>/mod.rs` with the math, `src/<kind>/kind.rs`
// with `impl Kind`), `mod <kind>;` and its `pub use` in lib.rs, and one line here
// (docs/geometry.md, "Adding a manifold").
component_kinds! {
    /// Unit quaternions, S³.
    Sphere3(Sphere3), point Quat(UnitQuat), tangent Vector4<f64>;
    /// SPD(d) matrices (affine-invariant metric).
    Spd(Spd), point Spd(SpdMatrix), tangent DMatrix<f64>;
    /// Rⁿ.
    Euclidean(Euclidean), point Vector(DVector<f64>), tangent DVector<f64>;
    /// The sphere Sⁿ, n ≥ 1 (S²: directions).
    Sphere(Sphere), point UnitVector(UnitVector), tangent DVector<f64>;
}
