//! SPD(d)'s registration: parameters `[d, transport]` (transport 0 = parallel, 1 = the paper's
//! isometry; optional), matrices on the wire as their d·d entries in row-major order.
//!
//! SPD(d)'s own baselines (Cholesky, Mandel) are parameterizations of `grl-actions`: they are
//! vectorisations of the matrix, not hooks every kind could have.

use crate::kind::{Kind, size_param};
use crate::{Manifold, ManifoldError, Spd, SpdMatrix, SpdTransport};
use nalgebra::DMatrix;

/// Largest SPD(d) a session may use.
pub const MAX_SPD_DIM: u32 = 32;

impl Kind for Spd {
    const NAME: &'static str = "spd";
    const PARAMS: &'static str =
        "[d] or [d, transport]: SPD(d), d in 1..=32; transport 0 = parallel (default), 1 = paper isometry";
    const POINT_KIND: &'static str = "SPD matrix";
    const TANGENT_KIND: &'static str = "symmetric matrix";
    const MAX_VALUES: usize = (MAX_SPD_DIM * MAX_SPD_DIM) as usize;

    fn from_params(params: &[u32]) -> Result<Self, ManifoldError> {
        let (d, transport) = match params {
            [d] => (*d, 0),
            [d, t] => (*d, *t),
            _ => {
                return Err(ManifoldError::InvalidParams {
                    kind: Self::NAME,
                    message: format!("takes [d] or [d, transport], got {} parameter(s)", params.len()),
                });
            }
        };
        let d = size_param(Self::NAME, "d", d, MAX_SPD_DIM)?;
        let transport = match transport {
            0 => SpdTransport::Parallel,
            1 => SpdTransport::PaperIsometry,
            t => {
                return Err(ManifoldError::InvalidParams {
                    kind: Self::NAME,
                    message: format!("transport must be 0 (parallel) or 1 (paper isometry), got {t}"),
                });
            }
        };
        Ok(Spd::with_transport(d, transport))
    }

    fn params(&self) -> Vec<u32> {
        let t = match self.transport_kind() {
            SpdTransport::Parallel => 0,
            SpdTransport::PaperIsometry => 1,
        };
        vec![self.d() as u32, t]
    }

    fn origin(&self) -> SpdMatrix {
        SpdMatrix::identity(self.d())
    }

    fn point_shape(&self) -> Vec<usize> {
        vec![self.d(), self.d()]
    }

    fn write_values(p: &SpdMatrix, out: &mut Vec<f64>) {
        let (d, m) = (p.d(), p.matrix());
        out.extend((0..d * d).map(|k| m[(k / d, k % d)]));
    }

    fn point_from_values(values: &[f64]) -> Result<SpdMatrix, ManifoldError> {
        let d = values.len().isqrt();
        if d == 0 || d * d != values.len() || values.len() > Self::MAX_VALUES {
            return Err(ManifoldError::InvalidParams {
                kind: Self::NAME,
                message: format!("a point has d*d values, d in 1..={MAX_SPD_DIM}; got {} values", values.len()),
            });
        }
        SpdMatrix::try_from_row_major(d, values)
    }

    fn of_point(p: &SpdMatrix) -> Self {
        Spd::new(p.d())
    }

    fn check_point(&self, p: &SpdMatrix) -> Result<(), ManifoldError> {
        Spd::check_point(self, p)
    }

    fn tangent_fits(&self, v: &DMatrix<f64>) -> bool {
        v.nrows() == self.d() && v.ncols() == self.d()
    }

    fn law_instances() -> Vec<(Self, f64)> {
        vec![(Spd::new(2), 0.8), (Spd::new(3), 0.8)]
    }
}

// `Manifold` is used through the trait bound of `Kind`.
const _: fn(&Spd) -> usize = <Spd as Manifold>::dim;
