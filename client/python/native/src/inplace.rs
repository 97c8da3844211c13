//! The in-place mapping API: `ActionMap.map_into` / `ActionMap.map_batch_into` write the
//! actions into a float64 numpy array the caller allocated once, so the hot path of a rollout
//! creates no Python object per call (the only allocations are the ones `grl_actions::ActionMap::map`
//! makes itself, and for a batch one scratch buffer and the snapshot of the bases that makes it
//! all or nothing).
//!
//! Layout of an action in `out` (its *flat action*): the components' points one after the other,
//! each in numpy order (`(w, x, y, z)`, SPD row-major, vectors as they are), `action_len` values;
//! a batch of `n` is `n` such rows. `out` may have any C-contiguous shape with that many values
//! per row: `(action_len,)`, or a one-component map's own point shape (`(4,)`, `(d, d)`), and
//! `(n, …)` for a batch.
//!
//! What is checked, each a typed Python exception before anything is mapped or written:
//! * `x` and `out` are numpy arrays of dtype float64 (`TypeError`: no silent conversion, which
//!   would allocate a copy per call);
//! * `x` has shape `(input_dim,)` (one env) or `(n, input_dim)` with `n` the number of envs of
//!   the bases (a batch); any strides (it is copied out first, so it may even share memory
//!   with `out`);
//! * `out` is writeable and C-contiguous, with `action_len` values (one env) or `n` rows of
//!   `action_len` values (`ValueError`);
//! * non-finite learner values and actions that cannot be formed are the map's `ValueError`s,
//!   with nothing changed: neither the bases nor `out` (a batch maps into a scratch buffer
//!   first).
//!
//! The arrays are read and written without rust-numpy's dynamic borrow tracking (its hash-map
//! bookkeeping of every borrow cost more than the S³ map itself): that is sound because the
//! GIL is held from the checks to the last write and no Python code runs in between — a batch
//! large enough to map with the GIL released ([`crate::DETACH_MIN_BATCH`] rows) maps from a
//! copy of `x` into a scratch buffer, and `out` is written only after the GIL is taken back.

use crate::{ActionMap, LocalBases, env_error, maybe_detach, value_error};
use grl_actions::LocalBases as Bases;
use grl_manifold::ComponentPoint;
use numpy::npyffi::{NPY_ARRAY_WRITEABLE, objects::_PyArray_GET_ITEM_DATA};
use numpy::{PyArrayDyn, PyArrayMethods, PyUntypedArray, PyUntypedArrayMethods};
use pyo3::exceptions::{PyIndexError, PyTypeError, PyValueError};
use pyo3::prelude::*;

/// Learner vectors up to this length are copied onto the stack (no allocation per call).
const STACK_INPUT: usize = 64;

/// `obj` as a float64 numpy array, or a `TypeError` naming `what` and what it is instead.
fn f64_array<'a, 'py>(obj: &'a Bound<'py, PyAny>, what: &str) -> PyResult<&'a Bound<'py, PyArrayDyn<f64>>> {
    if let Ok(a) = obj.cast::<PyArrayDyn<f64>>() {
        return Ok(a);
    }
    let found = match obj.cast::<PyUntypedArray>() {
        Ok(u) => format!("a numpy array of dtype {}", u.dtype()),
        Err(_) => format!("{}", obj.get_type().name()?),
    };
    Err(PyTypeError::new_err(format!("{what}: expected a float64 numpy array, got {found}")))
}

/// The shape as text, `(2, 3)`.
fn shape_text(shape: &[usize]) -> String {
    match shape {
        [n] => format!("({n},)"),
        s => format!("({})", s.iter().map(ToString::to_string).collect::<Vec<_>>().join(", ")),
    }
}

/// Copies `x` (any strides) into `dst` in C order. `dst.len()` is `x.len()`.
fn copy_in(x: &Bound<'_, PyArrayDyn<f64>>, dst: &mut [f64]) {
    // SAFETY (both reads): the GIL is held and no Python code runs while the slice or view
    // lives, so nothing writes the array meanwhile; they are only read.
    if x.is_c_contiguous()
        && let Ok(s) = unsafe { x.as_slice() }
    {
        // The common case, without building an ndarray view (its dynamic shape and strides
        // cost more than the copy).
        dst.copy_from_slice(s);
        return;
    }
    for (d, v) in dst.iter_mut().zip(unsafe { x.as_array() }.iter()) {
        *d = *v;
    }
}

/// `out` checked as a destination of `rows` flat actions of `width` values: writeable,
/// C-contiguous, `rows × width` values, and (for a batch) `rows` along its first axis.
fn check_out(out: &Bound<'_, PyArrayDyn<f64>>, rows: Option<usize>, width: usize) -> PyResult<()> {
    // SAFETY: `as_array_ptr` is a live numpy array object (the cast checked it), read with
    // the GIL held (as rust-numpy's own flag checks do).
    let writeable = unsafe { (*_PyArray_GET_ITEM_DATA(out.as_array_ptr())).flags } & NPY_ARRAY_WRITEABLE != 0;
    if !writeable {
        return Err(PyValueError::new_err("out: the array is read-only"));
    }
    if !out.is_c_contiguous() {
        return Err(PyValueError::new_err("out: the array is not C-contiguous (pass a fresh np.empty array)"));
    }
    let shape = out.shape();
    let ok = match rows {
        None => out.len() == width,
        Some(n) => shape.first() == Some(&n) && out.len() == n * width,
    };
    if !ok {
        let wanted = match rows {
            None => format!("{width} values"),
            Some(n) => format!("shape ({n}, {width}) or {n} rows of {width} values"),
        };
        return Err(PyValueError::new_err(format!("out: expected {wanted}, got shape {}", shape_text(shape))));
    }
    Ok(())
}

/// Writes a point's values in numpy order into `dst` (exactly its length).
fn put_point(p: &ComponentPoint, dst: &mut [f64]) {
    if let ComponentPoint::Quat(q) = p {
        dst.copy_from_slice(&q.to_array());
    } else if let ComponentPoint::Spd(s) = p {
        let (d, m) = (s.d(), s.matrix());
        for (k, v) in dst.iter_mut().enumerate() {
            *v = m[(k / d, k % d)];
        }
    } else if let ComponentPoint::Vector(v) = p {
        dst.copy_from_slice(v.as_slice());
    } else {
        // A point kind added later: through the allocating writer.
        let mut v = Vec::with_capacity(dst.len());
        crate::write_point(p, &mut v);
        dst.copy_from_slice(&v);
    }
}

/// Writes an action (one point per component) as one flat action into `dst`.
fn put_action(action: &[ComponentPoint], lens: &[usize], dst: &mut [f64]) {
    let mut at = 0;
    for (p, &len) in action.iter().zip(lens) {
        put_point(p, &mut dst[at..at + len]);
        at += len;
    }
}

/// A buffer of `k` values: on the stack when `k` ≤ [`STACK_INPUT`], else in `heap`.
fn input_buffer<'a>(k: usize, stack: &'a mut [f64; STACK_INPUT], heap: &'a mut Vec<f64>) -> &'a mut [f64] {
    if k <= STACK_INPUT {
        &mut stack[..k]
    } else {
        heap.resize(k, 0.0);
        heap
    }
}

/// `ActionMap.map_into`: one env's learner output `x` into `out`, advancing its bases.
pub(crate) fn map_into(
    m: &ActionMap,
    x: &Bound<'_, PyAny>,
    mut bases: PyRefMut<'_, LocalBases>,
    out: &Bound<'_, PyAny>,
    env: usize,
    state: Option<&Bound<'_, PyAny>>,
) -> PyResult<()> {
    let (x, out) = (f64_array(x, "x")?, f64_array(out, "out")?);
    let k = m.map.input_dim();
    if x.ndim() != 1 || x.len() != k {
        return Err(PyValueError::new_err(format!("x: expected shape ({k},), got {}", shape_text(x.shape()))));
    }
    check_out(out, None, m.action_len)?;
    let n_envs = bases.envs.len();
    let b = bases.envs.get_mut(env).ok_or_else(|| PyIndexError::new_err(format!("env {env} of {n_envs}")))?;
    let st = m.env_state(state)?;
    let mut stack = [0.0; STACK_INPUT];
    let mut heap = Vec::new();
    let values = input_buffer(k, &mut stack, &mut heap);
    copy_in(x, values);
    // `ActionMap::map` changes nothing on error, so the bases are mapped in place.
    let action = m.map.map(values, b, st.as_deref()).map_err(value_error)?;
    // SAFETY: checked C-contiguous and writeable above; the GIL is held and no Python code
    // runs until the slice is dropped, and `x` was copied out before.
    let dst = unsafe { out.as_slice_mut() }.map_err(value_error)?;
    put_action(&action, &m.point_lens, dst);
    Ok(())
}

/// `ActionMap.map_batch_into`: `x` of shape `(n, input_dim)` for the `n` envs of `bases` into
/// the `n` rows of `out`; all or nothing.
pub(crate) fn map_batch_into(
    py: Python<'_>,
    m: &ActionMap,
    x: &Bound<'_, PyAny>,
    mut bases: PyRefMut<'_, LocalBases>,
    out: &Bound<'_, PyAny>,
    state: Option<&Bound<'_, PyAny>>,
) -> PyResult<()> {
    let (x, out) = (f64_array(x, "x")?, f64_array(out, "out")?);
    let (k, n) = (m.map.input_dim(), bases.envs.len());
    if x.shape() != [n, k] {
        return Err(PyValueError::new_err(format!(
            "x: expected shape ({n}, {k}) for {n} envs, got {}",
            shape_text(x.shape())
        )));
    }
    let width = m.action_len;
    check_out(out, Some(n), width)?;
    let states = m.batch_states(state, n)?;
    if n == 1 {
        // One env: `ActionMap::map` is all or nothing by itself, so it maps in place and
        // writes `out` only on success, as `map_into` (no snapshot, no scratch).
        let st = states.as_ref().map(|s| s[0].as_slice());
        let mut stack = [0.0; STACK_INPUT];
        let mut heap = Vec::new();
        let values = input_buffer(k, &mut stack, &mut heap);
        copy_in(x, values);
        let action = m.map.map(values, &mut bases.envs[0], st).map_err(value_error)?;
        // SAFETY: as in `map_into`.
        let dst = unsafe { out.as_slice_mut() }.map_err(value_error)?;
        put_action(&action, &m.point_lens, dst);
        return Ok(());
    }
    let mut values = vec![0.0; n * k];
    copy_in(x, &mut values);
    let envs = &mut bases.envs;
    let lens = &m.point_lens;
    let scratch = maybe_detach(py, n, || -> Result<Vec<f64>, String> {
        let mut scratch = vec![0.0; n * width];
        let mut next: Vec<Bases> = envs.clone();
        for (i, b) in next.iter_mut().enumerate() {
            let st = states.as_ref().map(|s| s[i].as_slice());
            let action = m.map.map(&values[i * k..(i + 1) * k], b, st).map_err(|e| env_error(n, i, &e))?;
            put_action(&action, lens, &mut scratch[i * width..(i + 1) * width]);
        }
        envs.clone_from_slice(&next);
        Ok(scratch)
    })
    .map_err(value_error)?;
    // SAFETY: checked C-contiguous and writeable; the GIL is held again and no Python code
    // runs until the slice is dropped.
    let dst = unsafe { out.as_slice_mut() }.map_err(value_error)?;
    dst.copy_from_slice(&scratch);
    Ok(())
}

/// `bench_map_ns`: the floor of the Python boundary's benchmark — nanoseconds per
/// `grl_actions::ActionMap::map` call in a Rust loop, the same work as `calls` calls of
/// `map_into` on one env, episodes of `x`'s rows each from `L₀` (with a `previous_action`
/// base, L moves every call). Timed with `std::time::Instant` around the
/// whole loop, so it includes what the map allocates and drops.
pub(crate) fn bench_map_ns(m: &ActionMap, x: &Bound<'_, PyAny>, calls: usize) -> PyResult<f64> {
    let x = f64_array(x, "x")?;
    let k = m.map.input_dim();
    if x.ndim() != 2 || x.shape()[1] != k || x.shape()[0] == 0 {
        return Err(PyValueError::new_err(format!("x: expected shape (rows ≥ 1, {k}), got {}", shape_text(x.shape()))));
    }
    let mut values = vec![0.0; x.len()];
    copy_in(x, &mut values);
    let rows = values.len() / k;
    let mut bases = m.map.start_episode();
    let start = std::time::Instant::now();
    for i in 0..calls {
        let r = i % rows;
        if r == 0 {
            bases = m.map.start_episode();
        }
        let a = m.map.map(std::hint::black_box(&values[r * k..(r + 1) * k]), &mut bases, None).map_err(value_error)?;
        std::hint::black_box(a);
    }
    Ok(start.elapsed().as_secs_f64() * 1e9 / calls.max(1) as f64)
}
