//! `grl_client._native`: the server's action mapping and geometry for Python, with the same
//! Rust code the server runs (`grl-actions`, `grl-manifold`), so a mapping computed in the
//! client is bit-identical to the server's `Act` response (docs/python.md, "Native mapping").
//!
//! * [`ActionMap`] — built from a JSON description of the action space (one object per
//!   component, see [`config`]), the same settings a `SessionSpec` carries; `map_batch` maps a
//!   `(n, input_dim)` array of learner outputs for `n` envs at once.
//! * [`LocalBases`] — the per-env local bases `L` (paper Algorithm 1: `L₀`, then
//!   `L_{t+1} = a_t` for `previous_action`).
//! * `ActionMap.map_record` — one env's mapping and, in the same call, the step's encoded
//!   `StepRecord` for the asynchronous recorder ([`record`]); `step_record` encodes a step
//!   mapped elsewhere with the same encoder, the package's only one.
//! * [`Manifold`] — S³, SPD(d) and Rⁿ: `exp`/`log` in intrinsic coordinates, distance and
//!   parallel transport, batched over points.
//!
//! Arrays: quaternions `(w, x, y, z)` `(4,)`, SPD matrices `(d, d)`, vectors `(n,)`; a batch
//! adds a leading axis. Inputs are copied out of numpy before the GIL is released (batches of
//! at least [`DETACH_MIN_BATCH`] rows), so other Python threads run while a large batch maps.

mod config;
mod inplace;
mod record;

use grl_actions::{ActionMap as Map, LocalBases as Bases, MappingError};
use grl_manifold::{Component, ComponentPoint, Manifold as _, ManifoldError};
use numpy::prelude::*;
use numpy::{AllowTypeChange, PyArray1, PyArrayLike1, PyArrayLike2, PyArrayLikeDyn};
use pyo3::exceptions::{PyIndexError, PyValueError};
use pyo3::prelude::*;

/// A step's reference as Python passes it: one array per action component.
type Reference<'py> = Vec<PyArrayLikeDyn<'py, f64, AllowTypeChange>>;

/// What the `*_record` methods return: the actions (one array per component) and the records.
type Recorded<'py, R> = (Vec<Bound<'py, PyAny>>, R);

/// Batches of at least this many rows are mapped with the GIL released; below it releasing
/// and re-taking the GIL costs more than the mapping.
pub const DETACH_MIN_BATCH: usize = 64;

/// Most rows one call maps: the outputs are allocated before mapping.
pub const MAX_BATCH: usize = 1 << 20;

fn value_error(e: impl std::fmt::Display) -> PyErr {
    PyValueError::new_err(e.to_string())
}

/// The numpy shape of one point of `c` (the kind's `grl_manifold::Kind::point_shape`).
fn point_shape(c: &Component) -> Vec<usize> {
    c.point_shape()
}

fn point_len(c: &Component) -> usize {
    c.point_len()
}

/// A point's values in numpy order (`grl_manifold::Kind::write_values`): `(w, x, y, z)`, SPD
/// row-major, vectors as they are.
fn write_point(p: &ComponentPoint, out: &mut Vec<f64>) {
    p.write_values(out);
}

/// `values` (flat, numpy order) as a point of `c`, checked as the server checks a wire point.
fn read_point(c: &Component, values: &[f64]) -> Result<ComponentPoint, String> {
    config::point_of(c, values)
}

/// `(n, *shape)` float64 array from flat values.
fn batch_array<'py>(py: Python<'py>, n: usize, shape: &[usize], values: Vec<f64>) -> PyResult<Bound<'py, PyAny>> {
    let mut dims = Vec::with_capacity(shape.len() + 1);
    dims.push(n);
    dims.extend_from_slice(shape);
    Ok(PyArray1::from_vec(py, values).reshape(dims)?.into_any())
}

/// Rows of a 2-D array copied out of numpy (row-major), with the expected width.
fn rows(x: &PyArrayLike2<'_, f64, AllowTypeChange>, width: usize, what: &str) -> PyResult<(usize, Vec<f64>)> {
    let a = x.as_array();
    let (n, k) = a.dim();
    if k != width {
        return Err(PyValueError::new_err(format!("{what}: expected {width} values per row, got shape ({n}, {k})")));
    }
    if n > MAX_BATCH {
        return Err(PyValueError::new_err(format!("{what}: {n} rows exceed the limit of {MAX_BATCH}")));
    }
    Ok((n, a.iter().copied().collect()))
}

/// A batch of points of `c`: shape `(n, *point_shape)` or one point `point_shape` (n = 1).
fn point_rows(
    x: &PyArrayLikeDyn<'_, f64, AllowTypeChange>,
    c: &Component,
    what: &str,
) -> PyResult<(usize, bool, Vec<f64>)> {
    let a = x.as_array();
    let shape = point_shape(c);
    let (n, single) = if a.shape() == shape.as_slice() {
        (1, true)
    } else if a.ndim() == shape.len() + 1 && a.shape()[1..] == shape[..] {
        (a.shape()[0], false)
    } else {
        return Err(PyValueError::new_err(format!(
            "{what}: expected shape {shape:?} or (n, {}), got {:?}",
            shape.iter().map(ToString::to_string).collect::<Vec<_>>().join(", "),
            a.shape()
        )));
    };
    if n > MAX_BATCH {
        return Err(PyValueError::new_err(format!("{what}: {n} points exceed the limit of {MAX_BATCH}")));
    }
    Ok((n, single, a.iter().copied().collect()))
}

/// One point per component of `comps` (a step's action or reference), flat in numpy order
/// (`what` names it in errors): a wrong part count or shape is a `ValueError`.
fn component_points(
    parts: &[PyArrayLikeDyn<'_, f64, AllowTypeChange>],
    comps: &[Component],
    what: &str,
) -> PyResult<Vec<Vec<f64>>> {
    if parts.len() != comps.len() {
        return Err(PyValueError::new_err(format!(
            "{what}: {} parts for {} action components",
            parts.len(),
            comps.len()
        )));
    }
    parts
        .iter()
        .zip(comps)
        .enumerate()
        .map(|(i, (p, c))| match point_rows(p, c, &format!("{what} part {i}"))? {
            (1, true, v) => Ok(v),
            (n, _, _) => Err(PyValueError::new_err(format!("{what} part {i}: one point, not {n}"))),
        })
        .collect()
}

/// Runs `f` with the GIL released when the batch is large.
fn maybe_detach<T: Send>(py: Python<'_>, n: usize, f: impl FnOnce() -> T + Send) -> T {
    if n >= DETACH_MIN_BATCH { py.detach(f) } else { f() }
}

/// The per-env local bases of an [`ActionMap`] (one `L` per G-RL component and env).
#[pyclass(module = "grl_client._native")]
pub struct LocalBases {
    envs: Vec<Bases>,
}

#[pymethods]
impl LocalBases {
    /// How many envs these bases are for.
    fn __len__(&self) -> usize {
        self.envs.len()
    }

    /// The current local base of `component` in env `env`, or `None` for components without
    /// one (GPP, Cholesky, Mandel, passthrough, and `state` local bases).
    fn get<'py>(&self, py: Python<'py>, env: usize, component: usize) -> PyResult<Option<Bound<'py, PyAny>>> {
        let b = self.envs.get(env).ok_or_else(|| PyIndexError::new_err(format!("env {env} of {}", self.envs.len())))?;
        b.get(component)
            .map(|p| {
                let mut v = Vec::new();
                write_point(p, &mut v);
                let shape = p.shape();
                Ok(PyArray1::from_vec(py, v).reshape(shape)?.into_any())
            })
            .transpose()
    }
}

/// The server's action map (`grl_actions::ActionMap`): learner outputs → manifold actions.
///
/// `ActionMap(config)` with `config` a JSON list of components (see docs/python.md):
/// `{"manifold": {"kind": "sphere3"}, "parameterization": {"kind": "grl", "base": [1, 0, 0, 0],
/// "local": {"kind": "previous_action"}}}`, …
#[pyclass(module = "grl_client._native", frozen)]
pub struct ActionMap {
    map: Map,
    /// Which components take `L` from the state, and from which state part.
    state_parts: Vec<(usize, usize)>,
    /// Values of each component's point in a flat action ([`inplace`]).
    point_lens: Vec<usize>,
    /// Values of one flat action: the sum of `point_lens`.
    action_len: usize,
}

impl ActionMap {
    fn components(&self) -> &[Component] {
        self.map.space().components()
    }

    /// One env's state parts, if some component reads its local base from the state (`None`
    /// otherwise; an error when it does and no state is given).
    fn env_state(&self, state: Option<&Bound<'_, PyAny>>) -> PyResult<Option<Vec<ComponentPoint>>> {
        match (state, !self.state_parts.is_empty()) {
            (_, false) => Ok(None),
            (None, true) => Err(PyValueError::new_err("a component's local base is 'state': pass state")),
            (Some(s), true) => Ok(Some(self.state_points(s)?)),
        }
    }

    /// The state parts of each of `n` envs (`state` one entry per env), as [`Self::env_state`].
    fn batch_states(&self, state: Option<&Bound<'_, PyAny>>, n: usize) -> PyResult<Option<Vec<Vec<ComponentPoint>>>> {
        match (state, !self.state_parts.is_empty()) {
            (_, false) => Ok(None),
            (None, true) => Err(PyValueError::new_err("a component's local base is 'state': pass state (one per env)")),
            (Some(s), true) => {
                if s.len()? != n {
                    return Err(PyValueError::new_err(format!("state has {} entries for {n} envs", s.len()?)));
                }
                Ok(Some((0..n).map(|i| self.state_points(&s.get_item(i)?)).collect::<PyResult<Vec<_>>>()?))
            }
        }
    }

    /// The state parts the `state` components read, converted by each reader's manifold.
    fn state_points(&self, state: &Bound<'_, PyAny>) -> PyResult<Vec<ComponentPoint>> {
        let len = self.state_parts.iter().map(|&(_, s)| s + 1).max().unwrap_or(0);
        let mut out = vec![ComponentPoint::Vector(nalgebra::DVector::zeros(0)); len];
        for &(component, index) in &self.state_parts {
            let part = state.get_item(index).map_err(|e| {
                value_error(format!("component {component}: local base 'state' needs state part {index}: {e}"))
            })?;
            let arr: PyArrayLikeDyn<'_, f64, AllowTypeChange> = part.extract()?;
            let values: Vec<f64> = arr.as_array().iter().copied().collect();
            let c = &self.components()[component];
            out[index] = read_point(c, &values)
                .map_err(|e| value_error(format!("component {component}: state part {index}: {e}")))?;
        }
        Ok(out)
    }

    /// Per-component flat outputs as numpy arrays: one point's shape, or `(n, *shape)` for a
    /// batch of `n`.
    fn actions_out<'py>(
        &self,
        py: Python<'py>,
        batch: Option<usize>,
        flat: Vec<Vec<f64>>,
    ) -> PyResult<Vec<Bound<'py, PyAny>>> {
        self.components()
            .iter()
            .zip(flat)
            .map(|(c, v)| match batch {
                Some(n) => batch_array(py, n, &point_shape(c), v),
                None => Ok(PyArray1::from_vec(py, v).reshape(point_shape(c))?.into_any()),
            })
            .collect()
    }

    /// `map_batch` into per-component flat outputs (`values`: `n` rows of learner outputs).
    fn map_batch_flat(
        &self,
        py: Python<'_>,
        n: usize,
        values: &[f64],
        bases: &mut PyRefMut<'_, LocalBases>,
        state: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Vec<Vec<f64>>> {
        if n != bases.envs.len() {
            return Err(PyValueError::new_err(format!("x has {n} rows for {} envs", bases.envs.len())));
        }
        let states = self.batch_states(state, n)?;
        let envs = &mut bases.envs;
        maybe_detach(py, n, || self.map_rows(n, values, envs, states.as_deref())).map_err(value_error)
    }

    /// Maps one env's learner output into per-component flat outputs, advancing its bases.
    fn map_one(
        &self,
        values: &[f64],
        mut bases: PyRefMut<'_, LocalBases>,
        env: usize,
        state: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<Vec<Vec<f64>>> {
        let n_envs = bases.envs.len();
        let b = bases.envs.get_mut(env).ok_or_else(|| PyIndexError::new_err(format!("env {env} of {n_envs}")))?;
        let st = self.env_state(state)?.map(|s| vec![s]);
        self.map_rows(1, values, std::slice::from_mut(b), st.as_deref()).map_err(value_error)
    }

    /// Maps `n` rows into per-component flat outputs; on error no env's bases change.
    fn map_rows(
        &self,
        n: usize,
        x: &[f64],
        bases: &mut [Bases],
        states: Option<&[Vec<ComponentPoint>]>,
    ) -> Result<Vec<Vec<f64>>, String> {
        let comps = self.components();
        let mut out: Vec<Vec<f64>> = comps.iter().map(|c| Vec::with_capacity(n * point_len(c))).collect();
        let mut next = bases.to_vec();
        let k = self.map.input_dim();
        for (i, b) in next.iter_mut().enumerate() {
            let state = states.map(|s| s[i].as_slice());
            // One row is passed whole so that a wrong length is the server's `InputLength` error.
            let xi = if n == 1 { x } else { &x[i * k..(i + 1) * k] };
            let action = self.map.map(xi, b, state).map_err(|e| env_error(n, i, &e))?;
            for (o, p) in out.iter_mut().zip(&action) {
                write_point(p, o);
            }
        }
        bases.clone_from_slice(&next);
        Ok(out)
    }
}

fn env_error(n: usize, i: usize, e: &MappingError) -> String {
    if n == 1 { e.to_string() } else { format!("env {i}: {e}") }
}

#[pymethods]
impl ActionMap {
    #[new]
    fn new(config: &str) -> PyResult<Self> {
        let map = config::parse(config).map_err(value_error)?;
        let state_parts =
            (0..map.space().components().len()).filter_map(|i| map.state_index(i).map(|s| (i, s))).collect();
        let point_lens: Vec<usize> = map.space().components().iter().map(point_len).collect();
        let action_len = point_lens.iter().sum();
        Ok(ActionMap { map, state_parts, point_lens, action_len })
    }

    /// Learner values per action.
    #[getter]
    fn input_dim(&self) -> usize {
        self.map.input_dim()
    }

    /// The numpy shape of each component's action: `(4,)`, `(d, d)` or `(n,)`.
    #[getter]
    fn shapes(&self) -> Vec<Vec<usize>> {
        self.components().iter().map(point_shape).collect()
    }

    /// Values of one flat action (the components' points one after the other, numpy order):
    /// the row width of `map_batch_into`'s `out`.
    #[getter]
    fn action_len(&self) -> usize {
        self.action_len
    }

    /// Whether some component reads its local base from the state (then `map_batch` needs it).
    #[getter]
    fn needs_state(&self) -> bool {
        !self.state_parts.is_empty()
    }

    /// Fresh local bases (`L₀`) for `n_envs` envs.
    #[pyo3(signature = (n_envs = 1))]
    fn start_episode(&self, n_envs: usize) -> PyResult<LocalBases> {
        if n_envs > MAX_BATCH {
            return Err(PyValueError::new_err(format!("{n_envs} envs exceed the limit of {MAX_BATCH}")));
        }
        Ok(LocalBases { envs: vec![self.map.start_episode(); n_envs] })
    }

    /// Resets env `env`'s local bases to `L₀` (a new episode in that env).
    fn reset(&self, mut bases: PyRefMut<'_, LocalBases>, env: usize) -> PyResult<()> {
        let n = bases.envs.len();
        let b = bases.envs.get_mut(env).ok_or_else(|| PyIndexError::new_err(format!("env {env} of {n}")))?;
        *b = self.map.start_episode();
        Ok(())
    }

    /// Maps `x` of shape `(n, input_dim)` — one row per env of `bases` — and advances the
    /// bases. Returns one array per component, `(n, 4)`, `(n, d, d)` or `(n, m)`. `state`: for
    /// `state` local bases, one sequence of state parts per env. On error (a non-finite value,
    /// an overflowing SPD exp, a bad state) a `ValueError` names the env and nothing changes.
    #[pyo3(signature = (x, bases, state = None))]
    fn map_batch<'py>(
        &self,
        py: Python<'py>,
        x: PyArrayLike2<'py, f64, AllowTypeChange>,
        mut bases: PyRefMut<'py, LocalBases>,
        state: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Vec<Bound<'py, PyAny>>> {
        let (n, values) = rows(&x, self.map.input_dim(), "x")?;
        let out = self.map_batch_flat(py, n, &values, &mut bases, state.as_ref())?;
        self.actions_out(py, Some(n), out)
    }

    /// Maps one learner output `x` (`(input_dim,)`) for env `env` of `bases`; one array per
    /// component. `state`: the state parts, for `state` local bases.
    #[pyo3(signature = (x, bases, env = 0, state = None))]
    fn map<'py>(
        &self,
        py: Python<'py>,
        x: PyArrayLike1<'py, f64, AllowTypeChange>,
        bases: PyRefMut<'py, LocalBases>,
        env: usize,
        state: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Vec<Bound<'py, PyAny>>> {
        let values: Vec<f64> = x.as_array().iter().copied().collect();
        let out = self.map_one(&values, bases, env, state.as_ref())?;
        self.actions_out(py, None, out)
    }

    /// Maps one learner output `x` (float64, `(input_dim,)`) for env `env` of `bases` into
    /// `out` (float64, writeable, C-contiguous, `action_len` values: the flat action), creating
    /// no Python object; the in-place counterpart of `map` ([`inplace`]). Bad arrays are a
    /// `TypeError` (not float64 numpy arrays) or `ValueError`; on any error nothing changes.
    #[pyo3(signature = (x, bases, out, env = 0, state = None))]
    fn map_into(
        &self,
        x: &Bound<'_, PyAny>,
        bases: PyRefMut<'_, LocalBases>,
        out: &Bound<'_, PyAny>,
        env: usize,
        state: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        inplace::map_into(self, x, bases, out, env, state)
    }

    /// `map_batch` into `out`: `x` (float64, `(n, input_dim)`, one row per env of `bases`) into
    /// `out` (float64, writeable, C-contiguous, `n` rows of `action_len` values), creating no
    /// Python object; all or nothing (on error neither the bases nor `out` change).
    #[pyo3(signature = (x, bases, out, state = None))]
    fn map_batch_into(
        &self,
        py: Python<'_>,
        x: &Bound<'_, PyAny>,
        bases: PyRefMut<'_, LocalBases>,
        out: &Bound<'_, PyAny>,
        state: Option<&Bound<'_, PyAny>>,
    ) -> PyResult<()> {
        inplace::map_batch_into(py, self, x, bases, out, state)
    }

    /// The floor of the Python boundary's benchmark: nanoseconds per Rust
    /// `grl_actions::ActionMap::map` call, `calls` calls in a Rust loop cycling through the
    /// rows of `x` (`(rows, input_dim)`) on one env from `L₀` — what `calls` calls of
    /// `map_into` compute (`examples/boundary_cost.py`).
    fn bench_map_ns(&self, x: &Bound<'_, PyAny>, calls: usize) -> PyResult<f64> {
        inplace::bench_map_ns(self, x, calls)
    }

    /// As `map`, and the step's encoded `grl.v1.StepRecord` (`episode_id`, `step`,
    /// `x` as its `tangent_action`, the actions, `reference` — one array per component, or None
    /// — and `time_unix_ns`): `(actions, bytes)`. A reference of the wrong shape is a
    /// `ValueError`; nothing else is checked here (the server checks what it records).
    #[pyo3(signature = (x, bases, episode_id, step, time_unix_ns, reference = None, env = 0, state = None))]
    #[allow(clippy::too_many_arguments)]
    fn map_record<'py>(
        &self,
        py: Python<'py>,
        x: PyArrayLike1<'py, f64, AllowTypeChange>,
        bases: PyRefMut<'py, LocalBases>,
        episode_id: &str,
        step: u32,
        time_unix_ns: u64,
        reference: Option<Reference<'py>>,
        env: usize,
        state: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Recorded<'py, Bound<'py, pyo3::types::PyBytes>>> {
        let comps = self.components();
        let reference = reference.map(|parts| component_points(&parts, comps, "reference")).transpose()?;
        let tangent: Vec<f64> = x.as_array().iter().copied().collect();
        let flat = self.map_one(&tangent, bases, env, state.as_ref())?;
        let bytes = record::step_record(comps, episode_id, step, &tangent, &flat, reference.as_deref(), time_unix_ns);
        Ok((self.actions_out(py, None, flat)?, pyo3::types::PyBytes::new(py, &bytes)))
    }

    /// As `map_batch`, and each env's encoded `grl.v1.StepRecord` (as `map_record`):
    /// `(actions, [bytes per env])`. `episode_ids` and `steps`: one per env; `references`: one
    /// per env, each None or one array per component.
    #[pyo3(signature = (x, bases, episode_ids, steps, time_unix_ns, references = None, state = None))]
    #[allow(clippy::too_many_arguments)]
    fn map_batch_record<'py>(
        &self,
        py: Python<'py>,
        x: PyArrayLike2<'py, f64, AllowTypeChange>,
        mut bases: PyRefMut<'py, LocalBases>,
        episode_ids: Vec<String>,
        steps: Vec<u32>,
        time_unix_ns: u64,
        references: Option<Vec<Option<Reference<'py>>>>,
        state: Option<Bound<'py, PyAny>>,
    ) -> PyResult<Recorded<'py, Vec<Bound<'py, pyo3::types::PyBytes>>>> {
        let n = bases.envs.len();
        if episode_ids.len() != n || steps.len() != n || references.as_ref().is_some_and(|r| r.len() != n) {
            return Err(PyValueError::new_err(format!("episode_ids, steps and references: one per env ({n})")));
        }
        let references: Vec<Option<Vec<Vec<f64>>>> = match &references {
            None => vec![None; n],
            Some(per_env) => per_env
                .iter()
                .enumerate()
                .map(|(i, r)| {
                    r.as_ref()
                        .map(|parts| component_points(parts, self.components(), &format!("env {i}: reference")))
                        .transpose()
                })
                .collect::<PyResult<_>>()?,
        };
        let k = self.map.input_dim();
        let (rows_n, values) = rows(&x, k, "x")?;
        let flat = self.map_batch_flat(py, rows_n, &values, &mut bases, state.as_ref())?;
        let comps = self.components();
        let records = (0..n)
            .map(|i| {
                let action: Vec<Vec<f64>> = comps
                    .iter()
                    .zip(&flat)
                    .map(|(c, f)| f[i * point_len(c)..(i + 1) * point_len(c)].to_vec())
                    .collect();
                let tangent = &values[i * k..(i + 1) * k];
                let bytes = record::step_record(
                    comps,
                    &episode_ids[i],
                    steps[i],
                    tangent,
                    &action,
                    references[i].as_deref(),
                    time_unix_ns,
                );
                pyo3::types::PyBytes::new(py, &bytes)
            })
            .collect();
        Ok((self.actions_out(py, Some(n), flat)?, records))
    }
}

/// Applies `f` to each of the `n` equal rows of `rows`, appending `width` values per row.
fn from_rows(
    n: usize,
    width: usize,
    rows: &[f64],
    mut f: impl FnMut(&[f64], &mut Vec<f64>) -> Result<(), String>,
) -> Result<Vec<f64>, String> {
    let mut out = Vec::with_capacity(n * width);
    let step = rows.len().checked_div(n).unwrap_or(0);
    for i in 0..n {
        f(&rows[i * step..(i + 1) * step], &mut out).map_err(|e| if n == 1 { e } else { format!("row {i}: {e}") })?;
    }
    Ok(out)
}

fn geo(e: ManifoldError) -> String {
    e.to_string()
}

/// One manifold of `grl-manifold`: S³ (`Manifold.sphere3()`), SPD(d) (`Manifold.spd(d)`,
/// `transport="parallel"` or `"paper_isometry"`) or Rⁿ (`Manifold.euclidean(n)`). Methods take
/// one base point and a batch of rows; intrinsic coordinates are those the learner sees.
#[pyclass(module = "grl_client._native", frozen)]
pub struct Manifold {
    c: Component,
}

impl Manifold {
    fn base(&self, p: &PyArrayLikeDyn<'_, f64, AllowTypeChange>, what: &str) -> PyResult<ComponentPoint> {
        let values: Vec<f64> = p.as_array().iter().copied().collect();
        if p.as_array().shape() != point_shape(&self.c).as_slice() {
            return Err(PyValueError::new_err(format!(
                "{what}: expected shape {:?}, got {:?}",
                point_shape(&self.c),
                p.as_array().shape()
            )));
        }
        read_point(&self.c, &values).map_err(|e| value_error(format!("{what}: {e}")))
    }

    fn coords_out<'py>(&self, py: Python<'py>, n: usize, single: bool, v: Vec<f64>) -> PyResult<Bound<'py, PyAny>> {
        let k = self.c.dim();
        if single { Ok(PyArray1::from_vec(py, v).into_any()) } else { batch_array(py, n, &[k], v) }
    }

    fn points_out<'py>(&self, py: Python<'py>, n: usize, single: bool, v: Vec<f64>) -> PyResult<Bound<'py, PyAny>> {
        let shape = point_shape(&self.c);
        if single { Ok(PyArray1::from_vec(py, v).reshape(shape)?.into_any()) } else { batch_array(py, n, &shape, v) }
    }

    fn coord_rows(&self, c: &PyArrayLikeDyn<'_, f64, AllowTypeChange>) -> PyResult<(usize, bool, Vec<f64>)> {
        let a = c.as_array();
        let k = self.c.dim();
        let (n, single) = match a.shape() {
            [m] if *m == k => (1, true),
            [n, m] if *m == k => (*n, false),
            s => return Err(PyValueError::new_err(format!("coords: expected shape ({k},) or (n, {k}), got {s:?}"))),
        };
        if n > MAX_BATCH {
            return Err(PyValueError::new_err(format!("coords: {n} rows exceed the limit of {MAX_BATCH}")));
        }
        Ok((n, single, a.iter().copied().collect()))
    }
}

#[pymethods]
impl Manifold {
    /// S³, unit quaternions `(w, x, y, z)`.
    #[staticmethod]
    fn sphere3() -> Self {
        Manifold { c: Component::Sphere3(grl_manifold::Sphere3) }
    }

    /// SPD(d) with the affine-invariant metric.
    #[staticmethod]
    #[pyo3(signature = (d, transport = "parallel"))]
    fn spd(d: usize, transport: &str) -> PyResult<Self> {
        Ok(Manifold { c: config::spd_component(d, transport).map_err(value_error)? })
    }

    /// Rⁿ.
    #[staticmethod]
    fn euclidean(n: usize) -> PyResult<Self> {
        Ok(Manifold { c: config::euclidean_component(n).map_err(value_error)? })
    }

    /// Any registered kind by name and wire parameters, e.g. `Manifold.named("sphere", [2])`
    /// for S² (`Manifold.kinds()` lists them).
    #[staticmethod]
    #[pyo3(signature = (name, params = Vec::new()))]
    fn named(name: &str, params: Vec<u32>) -> PyResult<Self> {
        Ok(Manifold { c: config::named_component(name, &params).map_err(value_error)? })
    }

    /// The registered kinds: `[(name, what its parameters are), …]`.
    #[staticmethod]
    fn kinds() -> Vec<(&'static str, &'static str)> {
        grl_manifold::KIND_PARAMS.to_vec()
    }

    /// The kind's name (`"sphere3"`, `"spd"`, …) and wire parameters.
    #[getter]
    fn kind(&self) -> (&'static str, Vec<u32>) {
        (self.c.name(), self.c.params())
    }

    /// Intrinsic dimension (coordinates per tangent vector).
    #[getter]
    fn dim(&self) -> usize {
        self.c.dim()
    }

    /// The numpy shape of one point (`(4,)`, `(d, d)`, `(n,)`, `(n + 1,)`).
    #[getter]
    fn point_shape(&self) -> Vec<usize> {
        self.c.point_shape()
    }

    /// The kind's origin (identity quaternion, identity matrix, zeros, e₀).
    #[getter]
    fn origin<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyAny>> {
        self.points_out(py, 1, true, self.c.origin().values())
    }

    /// `Exp_base` of tangent vectors given by their coordinates at `base`: `(k,)` or `(n, k)`.
    fn exp_coords<'py>(
        &self,
        py: Python<'py>,
        base: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
        coords: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let p = self.base(&base, "base")?;
        let (n, single, rows) = self.coord_rows(&coords)?;
        let c = &self.c;
        let out = maybe_detach(py, n, || {
            from_rows(n, point_len(c), &rows, |x, out| {
                let v = c.from_coords(&p, x).map_err(geo)?;
                write_point(&c.exp(&p, &v).map_err(geo)?, out);
                Ok(())
            })
        })
        .map_err(value_error)?;
        self.points_out(py, n, single, out)
    }

    /// Coordinates at `base` of `Log_base(y)` for points `y`: one point or `(n, *shape)`.
    fn log_coords<'py>(
        &self,
        py: Python<'py>,
        base: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
        y: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let p = self.base(&base, "base")?;
        let (n, single, rows) = point_rows(&y, &self.c, "y")?;
        let c = &self.c;
        let out = maybe_detach(py, n, || {
            from_rows(n, c.dim(), &rows, |yv, out| {
                let q = read_point(c, yv)?;
                out.extend_from_slice(c.to_coords(&p, &c.log(&p, &q).map_err(geo)?).as_slice());
                Ok(())
            })
        })
        .map_err(value_error)?;
        self.coords_out(py, n, single, out)
    }

    /// The geodesic distance from `x` to each of the points `y`.
    fn dist<'py>(
        &self,
        py: Python<'py>,
        x: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
        y: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let p = self.base(&x, "x")?;
        let (n, single, rows) = point_rows(&y, &self.c, "y")?;
        let c = &self.c;
        let out = from_rows(n, 1, &rows, |yv, out| {
            let q = read_point(c, yv)?;
            out.push(c.dist(&p, &q));
            Ok(())
        })
        .map_err(value_error)?;
        if single { Ok(out[0].into_pyobject(py)?.into_any()) } else { Ok(PyArray1::from_vec(py, out).into_any()) }
    }

    /// Coordinates at `to` of the parallel transport `Γ_{from→to}` of tangent vectors given by
    /// their coordinates at `from`.
    fn transport_coords<'py>(
        &self,
        py: Python<'py>,
        from: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
        to: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
        coords: PyArrayLikeDyn<'py, f64, AllowTypeChange>,
    ) -> PyResult<Bound<'py, PyAny>> {
        let (a, b) = (self.base(&from, "from")?, self.base(&to, "to")?);
        let (n, single, rows) = self.coord_rows(&coords)?;
        let c = &self.c;
        let out = maybe_detach(py, n, || {
            from_rows(n, c.dim(), &rows, |x, out| {
                let v = c.from_coords(&a, x).map_err(geo)?;
                out.extend_from_slice(c.to_coords(&b, &c.transport(&a, &b, &v).map_err(geo)?).as_slice());
                Ok(())
            })
        })
        .map_err(value_error)?;
        self.coords_out(py, n, single, out)
    }
}

/// One step mapped elsewhere as an encoded `grl.v1.StepRecord`, by the encoder of
/// `ActionMap.map_record` ([`record`]): `manifolds` the action components' manifolds, `tangent`
/// the learner values, `action` (and `reference`, or None) one point per manifold in numpy
/// order. A part count other than the manifolds' or a part of the wrong shape is a `ValueError`;
/// nothing else is checked here (the server checks what it records).
#[pyfunction]
#[pyo3(signature = (manifolds, episode_id, step, tangent, action, time_unix_ns, reference = None))]
#[allow(clippy::too_many_arguments)]
fn step_record<'py>(
    py: Python<'py>,
    manifolds: Vec<PyRef<'py, Manifold>>,
    episode_id: &str,
    step: u32,
    tangent: PyArrayLike1<'py, f64, AllowTypeChange>,
    action: Reference<'py>,
    time_unix_ns: u64,
    reference: Option<Reference<'py>>,
) -> PyResult<Bound<'py, pyo3::types::PyBytes>> {
    let comps: Vec<Component> = manifolds.iter().map(|m| m.c).collect();
    let action = component_points(&action, &comps, "action")?;
    let reference = reference.map(|parts| component_points(&parts, &comps, "reference")).transpose()?;
    let tangent: Vec<f64> = tangent.as_array().iter().copied().collect();
    let bytes = record::step_record(&comps, episode_id, step, &tangent, &action, reference.as_deref(), time_unix_ns);
    Ok(pyo3::types::PyBytes::new(py, &bytes))
}

/// The extension module.
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<ActionMap>()?;
    m.add_class::<LocalBases>()?;
    m.add_class::<Manifold>()?;
    m.add_function(wrap_pyfunction!(step_record, m)?)?;
    m.add("DETACH_MIN_BATCH", DETACH_MIN_BATCH)?;
    m.add("MAX_BATCH", MAX_BATCH)?;
    Ok(())
}
