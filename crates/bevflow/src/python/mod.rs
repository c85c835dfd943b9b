//! The thin PyO3 layer: borrow the arrays, check their form, run the engine without the GIL,
//! turn engine errors into `fsfnet.errors.InputError`.

use std::borrow::Cow;
use std::sync::{Arc, Mutex};

use numpy::ndarray::{Array, Array2, IxDyn};
use numpy::prelude::*;
use numpy::{
    Element, PyArray1, PyArray2, PyArray3, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArray,
};
use pyo3::prelude::*;

use crate::estimate::{estimate_homography as estimate_core, EstimateParams};
use crate::forecast::{check_forecast_input, forecast_into, ForecastParams, Motion};
use crate::homography::Homography;
use crate::ransac::{find_homography as ransac_core, RansacParams};
use crate::Grid;

mod scan;

pyo3::import_exception!(fsfnet.errors, InputError);

fn input_error(argument: &str, message: impl std::fmt::Display) -> PyErr {
    InputError::new_err(format!("{argument}: {message}"))
}

impl From<crate::InputError> for PyErr {
    fn from(e: crate::InputError) -> Self {
        InputError::new_err(e.to_string())
    }
}

/// A borrowed (or, when not contiguous, copied) array with its shape.
pub(crate) struct Input<'a, T: Clone> {
    pub(crate) shape: Vec<usize>,
    pub(crate) data: Cow<'a, [T]>,
}

/// Borrows `obj` as a numpy array of `T`, any strides; `form` says what was expected.
pub(crate) fn borrow<'py, T: Element>(
    obj: &Bound<'py, PyAny>,
    argument: &'static str,
    form: &str,
) -> PyResult<PyReadonlyArrayDyn<'py, T>> {
    let Ok(array) = obj.cast::<PyArrayDyn<T>>() else {
        let found = match obj.cast::<PyUntypedArray>() {
            Ok(a) => format!("an array of dtype {}", a.dtype()),
            Err(_) => format!("{}", obj.get_type().name()?),
        };
        return Err(input_error(
            argument,
            format!("expected {form}, got {found}"),
        ));
    };
    array
        .try_readonly()
        .map_err(|e| input_error(argument, format!("cannot read the array: {e}")))
}

/// The shape and the C-order contents of a borrowed array (copied unless C-contiguous:
/// `as_slice` also accepts Fortran order, whose memory is not in C order). A copy too large
/// for memory (a broadcast view, say) is a `MemoryError`, never an abort.
pub(crate) fn contents<'a, T: Element + Copy>(
    array: &'a PyReadonlyArrayDyn<'_, T>,
) -> PyResult<Input<'a, T>> {
    let shape = array.shape().to_vec();
    let data = match array.as_slice() {
        Ok(slice) if array.is_c_contiguous() => Cow::Borrowed(slice),
        _ => {
            let mut copy = Vec::new();
            copy.try_reserve_exact(array.len()).map_err(|_| {
                pyo3::exceptions::PyMemoryError::new_err(format!(
                    "cannot copy an array of shape {shape:?} into C order: not enough memory"
                ))
            })?;
            copy.extend(array.as_array().iter().copied());
            Cow::Owned(copy)
        }
    };
    Ok(Input { shape, data })
}

/// The grid of the last three axes of `shape`, which must have at least `min_ndim` axes.
fn grid_of(shape: &[usize], argument: &'static str, min_ndim: usize, form: &str) -> PyResult<Grid> {
    if shape.len() < min_ndim {
        return Err(input_error(
            argument,
            format!("expected {form}, got shape {shape:?}"),
        ));
    }
    let n = shape.len();
    Ok(Grid::new(
        argument,
        shape[n - 3],
        shape[n - 2],
        shape[n - 1],
    )?)
}

fn homography_from(input: &Input<'_, f64>, argument: &'static str) -> PyResult<Homography> {
    if input.shape != [3, 3] {
        return Err(input_error(
            argument,
            format!(
                "expected a (3, 3) float64 homography, got shape {:?}",
                input.shape
            ),
        ));
    }
    Ok(Homography::from_row_slice(&input.data))
}

fn homography_to_py<'py>(py: Python<'py>, h: &Homography) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((3, 3), |(i, j)| h[(i, j)]).into_pyarray(py)
}

pub(crate) fn to_py<'py, T: Element>(
    py: Python<'py>,
    shape: Vec<usize>,
    data: Vec<T>,
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let array = Array::from_shape_vec(IxDyn(&shape), data)
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
    Ok(array.into_pyarray(py))
}

/// At most this many threads per core: more only adds switching (and each pool's threads
/// live as long as the pool).
const THREADS_PER_CORE: usize = 4;

/// A rayon pool of `threads` threads (checked by [`check_threads`]). One pool is kept, the
/// last one asked for, so calls with ever other counts never pile up threads.
fn pool(threads: usize) -> PyResult<Arc<rayon::ThreadPool>> {
    static POOL: Mutex<Option<Arc<rayon::ThreadPool>>> = Mutex::new(None);
    let mut cached = POOL
        .lock()
        .map_err(|_| pyo3::exceptions::PyRuntimeError::new_err("thread pool cache poisoned"))?;
    if let Some(p) = cached
        .as_ref()
        .filter(|p| p.current_num_threads() == threads)
    {
        return Ok(Arc::clone(p));
    }
    let built = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
    let built = Arc::new(built);
    *cached = Some(Arc::clone(&built)); // the pool replaced ends when its last call does
    Ok(built)
}

/// `threads`, when given, is 1 to a few per core.
pub(crate) fn check_threads(threads: Option<usize>) -> PyResult<()> {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let cap = THREADS_PER_CORE * cores;
    match threads {
        Some(0) => Err(input_error(
            "threads",
            "expected None or an integer >= 1, got 0",
        )),
        Some(n) if n > cap => Err(input_error(
            "threads",
            format!("expected at most {cap} ({THREADS_PER_CORE} per core of {cores}), got {n}"),
        )),
        _ => Ok(()),
    }
}

/// Runs `f` with the GIL released, on `threads` threads when given.
pub(crate) fn detached<T: Send>(
    py: Python<'_>,
    threads: Option<usize>,
    f: impl FnOnce() -> crate::Result<T> + Send,
) -> PyResult<T> {
    match threads {
        None => Ok(py.detach(f)?),
        Some(n) => {
            let p = pool(n)?;
            Ok(py.detach(|| p.install(f))?)
        }
    }
}

/// Height map `(..., X, Y)` of label volumes `(..., X, Y, Z)`.
#[pyfunction]
fn height_map<'py>(
    py: Python<'py>,
    vol: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    const FORM: &str = "a uint8 label array of shape (..., X, Y, Z)";
    let vol_array = borrow::<u8>(vol, "vol", FORM)?;
    let input = contents(&vol_array)?;
    let grid = grid_of(&input.shape, "vol", 3, FORM)?;
    let data = &input.data;
    let out = detached(py, None, || crate::height_maps(data, grid))?;
    to_py(py, input.shape[..input.shape.len() - 1].to_vec(), out)
}

/// Nearest-neighbour column warp of `(..., X, Y, Z)` volumes by `H`.
#[pyfunction]
#[pyo3(name = "warp")]
fn warp_volume<'py>(
    py: Python<'py>,
    vol: &Bound<'py, PyAny>,
    h: &Bound<'py, PyAny>,
) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    const FORM: &str = "a uint8 label array of shape (..., X, Y, Z)";
    let vol_array = borrow::<u8>(vol, "vol", FORM)?;
    let input = contents(&vol_array)?;
    let grid = grid_of(&input.shape, "vol", 3, FORM)?;
    let h_array = borrow::<f64>(h, "H", "a (3, 3) float64 homography")?;
    let h = homography_from(&contents(&h_array)?, "H")?;
    let data = &input.data;
    let out = detached(py, None, || crate::warp(data, grid, &h))?;
    to_py(py, input.shape.clone(), out)
}

/// BEV flow `H p - p` as `(X, Y, 2)` float32, channels `(du, dv)`.
#[pyfunction]
fn flow<'py>(
    py: Python<'py>,
    h: &Bound<'py, PyAny>,
    rows: usize,
    cols: usize,
) -> PyResult<Bound<'py, PyArray3<f32>>> {
    let h_array = borrow::<f64>(h, "H", "a (3, 3) float64 homography")?;
    let h = homography_from(&contents(&h_array)?, "H")?;
    if rows == 0 || cols == 0 {
        return Err(input_error(
            "shape",
            format!("expected a non-empty (X, Y) grid, got ({rows}, {cols})"),
        ));
    }
    let out = detached(py, None, || crate::flow(&h, rows, cols))?;
    let array = Array::from_shape_vec((rows, cols, 2), out)
        .map_err(|e| pyo3::exceptions::PyRuntimeError::new_err(e.to_string()))?;
    Ok(array.into_pyarray(py))
}

fn points(input: &Input<'_, f64>, argument: &'static str) -> PyResult<Vec<[f64; 2]>> {
    if input.shape.len() != 2 || input.shape[1] != 2 {
        return Err(input_error(
            argument,
            format!(
                "expected an (N, 2) float64 array of points, got shape {:?}",
                input.shape
            ),
        ));
    }
    Ok(input.data.chunks_exact(2).map(|p| [p[0], p[1]]).collect())
}

type HomographyAndMask<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<bool>>);

/// RANSAC homography on given correspondences; `(H, inlier_mask)`.
#[pyfunction]
#[pyo3(signature = (src_pts, dst_pts, ransac_threshold=3.0, max_iters=2000, confidence=0.995, seed=0, refine=true))]
#[allow(clippy::too_many_arguments)]
fn find_homography<'py>(
    py: Python<'py>,
    src_pts: &Bound<'py, PyAny>,
    dst_pts: &Bound<'py, PyAny>,
    ransac_threshold: f64,
    max_iters: usize,
    confidence: f64,
    seed: u64,
    refine: bool,
) -> PyResult<HomographyAndMask<'py>> {
    const FORM: &str = "an (N, 2) float64 array of points";
    let src_pts_array = borrow::<f64>(src_pts, "src_pts", FORM)?;
    let src = points(&contents(&src_pts_array)?, "src_pts")?;
    let dst_pts_array = borrow::<f64>(dst_pts, "dst_pts", FORM)?;
    let dst = points(&contents(&dst_pts_array)?, "dst_pts")?;
    let params = RansacParams {
        threshold: ransac_threshold,
        max_iters,
        confidence,
        seed,
        refine_iters: if refine { 10 } else { 0 },
    };
    let fit = detached(py, None, || ransac_core(&src, &dst, &params))?;
    let (h, mask) = match fit {
        Some(f) => (f.h, f.inliers),
        None => (Homography::identity(), vec![false; src.len()]),
    };
    Ok((homography_to_py(py, &h), PyArray1::from_vec(py, mask)))
}

/// Options of the estimate; `model` is "homography" or "rigid".
fn estimate_params(ransac_threshold: f64, seed: u64, model: &str) -> PyResult<EstimateParams> {
    let mut params = EstimateParams::default();
    params.ransac.threshold = ransac_threshold;
    params.ransac.seed = seed;
    params.rigid = match model {
        "homography" => false,
        "rigid" => true,
        other => {
            return Err(input_error(
                "model",
                format!("expected \"homography\" or \"rigid\", got {other:?}"),
            ))
        }
    };
    Ok(params)
}

/// Homography between two height maps and its inlier ratio.
#[pyfunction]
#[pyo3(signature = (h0, h1, ransac_threshold=1.0, seed=0, model="homography"))]
fn estimate_homography<'py>(
    py: Python<'py>,
    h0: &Bound<'py, PyAny>,
    h1: &Bound<'py, PyAny>,
    ransac_threshold: f64,
    seed: u64,
    model: &str,
) -> PyResult<(Bound<'py, PyArray2<f64>>, f64)> {
    const FORM: &str = "a uint8 height map of shape (X, Y)";
    let h0_array = borrow::<u8>(h0, "h0", FORM)?;
    let a = contents(&h0_array)?;
    let h1_array = borrow::<u8>(h1, "h1", FORM)?;
    let b = contents(&h1_array)?;
    if a.shape.len() != 2 {
        return Err(input_error(
            "h0",
            format!("expected {FORM}, got shape {:?}", a.shape),
        ));
    }
    if b.shape != a.shape {
        return Err(input_error(
            "h1",
            format!("expected the shape of h0 {:?}, got {:?}", a.shape, b.shape),
        ));
    }
    let params = estimate_params(ransac_threshold, seed, model)?;
    let (rows, cols) = (a.shape[0], a.shape[1]);
    let (da, db) = (&a.data, &b.data);
    let (h, ratio) = detached(py, None, || estimate_core(da, db, rows, cols, &params))?;
    Ok((homography_to_py(py, &h), ratio))
}

/// The coarse forecast `(steps, X, Y, Z)` of a history `(T, X, Y, Z)`, or `(B, steps, ...)`.
#[pyfunction]
#[pyo3(signature = (history, steps=4, motion="last-pair", ego_motion=None, ransac_threshold=1.0, seed=0, threads=None, model="homography"))]
#[allow(clippy::too_many_arguments)]
fn forecast<'py>(
    py: Python<'py>,
    history: &Bound<'py, PyAny>,
    steps: usize,
    motion: &str,
    ego_motion: Option<&Bound<'py, PyAny>>,
    ransac_threshold: f64,
    seed: u64,
    threads: Option<usize>,
    model: &str,
) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    const FORM: &str = "a uint8 label array of shape (T, X, Y, Z) or (B, T, X, Y, Z)";
    let history_array = borrow::<u8>(history, "history", FORM)?;
    let input = contents(&history_array)?;
    let ndim = input.shape.len();
    if ndim != 4 && ndim != 5 {
        return Err(input_error(
            "history",
            format!("expected {FORM}, got shape {:?}", input.shape),
        ));
    }
    let grid = grid_of(&input.shape, "history", 4, FORM)?;
    let (batch, frames) = if ndim == 5 {
        (input.shape[0], input.shape[1])
    } else {
        (1, input.shape[0])
    };
    let motion = match motion {
        "last-pair" => Motion::LastPair,
        "constant-velocity" => Motion::ConstantVelocity,
        "instances" => Motion::Instances,
        other => {
            return Err(input_error(
                "motion",
                format!(
                    "expected \"last-pair\", \"constant-velocity\" or \"instances\", got {other:?}"
                ),
            ))
        }
    };
    let estimate = estimate_params(ransac_threshold, seed, model)?;
    let params = ForecastParams {
        steps,
        motion,
        estimate,
        objects: Default::default(),
        // one thread: the calling one (a one-thread pool would only move the work to a core
        // whose caches do not hold the input)
        parallel: threads != Some(1),
    };
    let ego = match ego_motion {
        None => None,
        Some(obj) => Some(ego_homographies(obj, batch, steps)?),
    };
    let data = &input.data;
    check_forecast_input(data, batch, frames, grid, &params, ego.as_deref())?;
    check_threads(threads)?;
    let threads = match threads {
        Some(1) => None,
        Some(n) if n > 1 && batch == 1 => None, // one sequence runs on the calling thread
        other => other,
    };
    let mut shape = input.shape.clone();
    shape[ndim - 4] = steps;
    let out = empty_u8(py, &shape)?;
    {
        let mut writable = out.try_readwrite().map_err(|e| {
            pyo3::exceptions::PyRuntimeError::new_err(format!("output not writable: {e}"))
        })?;
        let slice = writable.as_slice_mut().map_err(|e| {
            pyo3::exceptions::PyRuntimeError::new_err(format!("output not contiguous: {e}"))
        })?;
        detached(py, threads, || {
            forecast_into(data, batch, frames, grid, &params, ego.as_deref(), slice)
        })?;
    }
    Ok(out)
}

/// `numpy.empty(shape, uint8)`: memory the engine overwrites whole, so never zero-filled
/// (a zero fill of a batch's output cost as much as its warps).
fn empty_u8<'py>(py: Python<'py>, shape: &[usize]) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    let shape = pyo3::types::PyTuple::new(py, shape)?;
    let array = py
        .import("numpy")?
        .getattr("empty")?
        .call1((shape, "uint8"))?;
    Ok(array.cast_into::<PyArrayDyn<u8>>()?)
}

/// `B * steps` homographies from `(steps, 3, 3)` (shared by the batch) or `(B, steps, 3, 3)`.
fn ego_homographies<'py>(
    obj: &Bound<'py, PyAny>,
    batch: usize,
    steps: usize,
) -> PyResult<Vec<Homography>> {
    const FORM: &str = "a float64 array of shape (steps, 3, 3) or (B, steps, 3, 3)";
    let array = borrow::<f64>(obj, "ego_motion", FORM)?;
    let input = contents(&array)?;
    let s = &input.shape;
    let shared = s.len() == 3 && s[0] == steps && s[1..] == [3, 3];
    let per_sequence = s.len() == 4 && s[0] == batch && s[1] == steps && s[2..] == [3, 3];
    if !shared && !per_sequence {
        return Err(input_error(
            "ego_motion",
            format!("expected {FORM} with steps = {steps} and B = {batch}, got shape {s:?}"),
        ));
    }
    let hs: Vec<Homography> = input
        .data
        .chunks_exact(9)
        .map(Homography::from_row_slice)
        .collect();
    Ok(if shared {
        (0..batch).flat_map(|_| hs.iter().copied()).collect()
    } else {
        hs
    })
}

#[pymodule]
fn _bevflow(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("FREE", crate::FREE)?;
    m.add("SIMD", crate::simd::level())?;
    m.add_function(wrap_pyfunction!(height_map, m)?)?;
    m.add_function(wrap_pyfunction!(warp_volume, m)?)?;
    m.add_function(wrap_pyfunction!(flow, m)?)?;
    m.add_function(wrap_pyfunction!(find_homography, m)?)?;
    m.add_function(wrap_pyfunction!(estimate_homography, m)?)?;
    m.add_function(wrap_pyfunction!(forecast, m)?)?;
    m.add_function(wrap_pyfunction!(scan::selective_scan_forward, m)?)?;
    m.add_function(wrap_pyfunction!(scan::selective_scan_backward, m)?)?;
    Ok(())
}
