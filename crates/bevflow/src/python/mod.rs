//! The thin PyO3 layer: borrow the arguments, call the engine (which checks them) without
//! the GIL, turn its errors into `fsfnet.errors.InputError`. Nothing is checked here but
//! what reading an argument needs: a numpy array's dtype, a scalar's type.

use std::fmt::Display;
use std::sync::{Arc, Mutex};

use numpy::ndarray::{Array2, ArrayD, IxDyn};
use numpy::prelude::*;
use numpy::{Element, PyArray1, PyArray2, PyArrayDyn, PyReadonlyArrayDyn, PyUntypedArray};
use pyo3::conversion::FromPyObjectOwned;
use pyo3::exceptions::{PyMemoryError, PyRuntimeError};
use pyo3::prelude::*;
use pyo3::types::{PyBool, PyTuple};

use crate::estimate::{estimate_homography as estimate_core, map_size, EstimateParams};
use crate::forecast::{EgoMotion, Forecast, ForecastParams, HistoryShape, Motion, MAX_STEPS};
use crate::homography::{self, Homography};
use crate::ransac::{find_homography as ransac_core, points, RansacParams};
use crate::threads::check_threads;
use crate::warp::Edge;
use crate::Grid;

mod fusion;
mod lookup;
mod losses;
mod rows;
mod scan;

pyo3::import_exception!(fsfnet.errors, InputError);

fn input_error(argument: &str, message: impl Display) -> PyErr {
    InputError::new_err(format!("{argument}: {message}"))
}

impl From<crate::InputError> for PyErr {
    fn from(e: crate::InputError) -> Self {
        InputError::new_err(e.to_string())
    }
}

/// An array argument: a numpy array of `T`, any strides, read in C order (numpy's memory
/// when C-contiguous, else a copy).
pub(crate) struct Array<'py, T: Element> {
    array: PyReadonlyArrayDyn<'py, T>,
    copy: Option<Vec<T>>,
}

impl<'py, T: Element + Copy> Array<'py, T> {
    /// Reads `obj`; `form` says what was expected, in the error when it is no array of `T`.
    /// A copy too large for memory (of a broadcast view, say) is a `MemoryError`.
    pub(crate) fn read(obj: &Bound<'py, PyAny>, argument: &str, form: &str) -> PyResult<Self> {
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
        let array = array
            .try_readonly()
            .map_err(|e| input_error(argument, format!("cannot read the array: {e}")))?;
        // `as_slice` also takes Fortran order, whose memory is not in C order
        let copy = if array.is_c_contiguous() {
            None
        } else {
            let mut copy = Vec::new();
            copy.try_reserve_exact(array.len()).map_err(|_| {
                PyMemoryError::new_err(format!(
                    "cannot copy an array of shape {:?} into C order: not enough memory",
                    array.shape()
                ))
            })?;
            copy.extend(array.as_array().iter().copied());
            Some(copy)
        };
        Ok(Self { array, copy })
    }

    /// [`Array::read`] of an argument that may be `None`.
    pub(crate) fn optional(
        obj: Option<&Bound<'py, PyAny>>,
        argument: &str,
        form: &str,
    ) -> PyResult<Option<Self>> {
        obj.map(|o| Self::read(o, argument, form)).transpose()
    }

    pub(crate) fn shape(&self) -> &[usize] {
        self.array.shape()
    }

    /// The elements in C order.
    pub(crate) fn data(&self) -> &[T] {
        match &self.copy {
            Some(copy) => copy,
            // C-contiguous, so always a slice
            None => self.array.as_slice().unwrap_or(&[]),
        }
    }
}

/// A scalar argument as given: a `T` (a bool is no number), or the `repr` of what came
/// instead, which [`Scalar::get`] names in an `InputError` (not PyO3's `TypeError`, which
/// says nothing of the values the engine takes).
pub(crate) enum Scalar<T> {
    Is(T),
    Not(String),
}

impl<T> Scalar<T> {
    /// The value, or an error saying that `argument` should be `form`.
    fn get(self, argument: &str, form: impl Display) -> PyResult<T> {
        match self {
            Scalar::Is(value) => Ok(value),
            Scalar::Not(repr) => Err(input_error(
                argument,
                format!("expected {form}, got {repr}"),
            )),
        }
    }
}

impl<'a, 'py, T: FromPyObjectOwned<'py>> FromPyObject<'a, 'py> for Scalar<T> {
    type Error = PyErr;

    fn extract(obj: Borrowed<'a, 'py, PyAny>) -> PyResult<Self> {
        if !obj.is_instance_of::<PyBool>() {
            if let Ok(value) = obj.extract::<T>() {
                return Ok(Scalar::Is(value));
            }
        }
        Ok(Scalar::Not(obj.repr()?.to_string()))
    }
}

const VOLUMES: &str = "a uint8 label array of shape (..., X, Y, Z)";
const HOMOGRAPHY: &str = "a (3, 3) float64 homography";

/// A `(3, 3)` float64 array argument.
fn homography_arg(obj: &Bound<'_, PyAny>, argument: &'static str) -> PyResult<Homography> {
    let array = Array::<f64>::read(obj, argument, HOMOGRAPHY)?;
    Ok(homography::from_array(
        argument,
        array.shape(),
        array.data(),
    )?)
}

fn homography_to_py<'py>(py: Python<'py>, h: &Homography) -> Bound<'py, PyArray2<f64>> {
    Array2::from_shape_fn((3, 3), |(i, j)| h[(i, j)]).into_pyarray(py)
}

pub(crate) fn to_py<'py, T: Element>(
    py: Python<'py>,
    shape: &[usize],
    data: Vec<T>,
) -> PyResult<Bound<'py, PyArrayDyn<T>>> {
    let array = ArrayD::from_shape_vec(IxDyn(shape), data)
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    Ok(array.into_pyarray(py))
}

/// A rayon pool of `threads` threads (checked by [`check_threads`]). One pool is kept, the
/// last one asked for, so calls with ever other counts never pile up threads.
fn pool(threads: usize) -> PyResult<Arc<rayon::ThreadPool>> {
    static POOL: Mutex<Option<Arc<rayon::ThreadPool>>> = Mutex::new(None);
    let mut cached = POOL
        .lock()
        .map_err(|_| PyRuntimeError::new_err("thread pool cache poisoned"))?;
    if let Some(p) = cached
        .as_ref()
        .filter(|p| p.current_num_threads() == threads)
    {
        return Ok(Arc::clone(p));
    }
    let built = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .map_err(|e| PyRuntimeError::new_err(e.to_string()))?;
    let built = Arc::new(built);
    *cached = Some(Arc::clone(&built)); // the pool replaced ends when its last call does
    Ok(built)
}

/// Runs `f` with the GIL released, on a pool of `threads` threads when given (a count that
/// passed [`check_threads`]).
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
    let vol = Array::<u8>::read(vol, "vol", VOLUMES)?;
    let grid = Grid::of_volumes("vol", vol.shape())?;
    let data = vol.data();
    let out = detached(py, None, || crate::height_maps(data, grid))?;
    let shape = vol.shape();
    to_py(py, &shape[..shape.len() - 1], out) // (..., X, Y, Z): at least 3 axes
}

/// Nearest-neighbour column warp of `(..., X, Y, Z)` volumes by `H`.
#[pyfunction]
#[pyo3(name = "warp", signature = (vol, h, edge=Scalar::Is("free".into())), text_signature = "(vol, h, edge='free')")]
fn warp_volume<'py>(
    py: Python<'py>,
    vol: &Bound<'py, PyAny>,
    h: &Bound<'py, PyAny>,
    edge: Scalar<String>,
) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    let vol = Array::<u8>::read(vol, "vol", VOLUMES)?;
    let grid = Grid::of_volumes("vol", vol.shape())?;
    let h = homography_arg(h, "H")?;
    let edge = Edge::parse(&edge.get("edge", "a string")?)?;
    let data = vol.data();
    let out = detached(py, None, || crate::warp(data, grid, &h, edge))?;
    to_py(py, vol.shape(), out)
}

/// BEV flow `H p - p` as `(X, Y, 2)` float32, channels `(du, dv)`.
#[pyfunction]
fn flow<'py>(
    py: Python<'py>,
    h: &Bound<'py, PyAny>,
    rows: Scalar<usize>,
    cols: Scalar<usize>,
) -> PyResult<Bound<'py, PyArrayDyn<f32>>> {
    let h = homography_arg(h, "H")?;
    let rows = rows.get("shape", "an integer >= 1")?;
    let cols = cols.get("shape", "an integer >= 1")?;
    let out = detached(py, None, || crate::flow(&h, rows, cols))?;
    to_py(py, &[rows, cols, 2], out)
}

type HomographyAndMask<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<bool>>);

/// RANSAC homography on given correspondences; `(H, inlier_mask)`.
#[pyfunction]
#[pyo3(
    signature = (src_pts, dst_pts, ransac_threshold=Scalar::Is(3.0), max_iters=Scalar::Is(2000), confidence=Scalar::Is(0.995), seed=Scalar::Is(0), refine=true),
    text_signature = "(src_pts, dst_pts, ransac_threshold=3.0, max_iters=2000, confidence=0.995, seed=0, refine=True)"
)]
#[allow(clippy::too_many_arguments)]
fn find_homography<'py>(
    py: Python<'py>,
    src_pts: &Bound<'py, PyAny>,
    dst_pts: &Bound<'py, PyAny>,
    ransac_threshold: Scalar<f64>,
    max_iters: Scalar<usize>,
    confidence: Scalar<f64>,
    seed: Scalar<u64>,
    refine: bool,
) -> PyResult<HomographyAndMask<'py>> {
    const POINTS: &str = "an (N, 2) float64 array of points";
    let src = Array::<f64>::read(src_pts, "src_pts", POINTS)?;
    let src = points("src_pts", src.shape(), src.data())?;
    let dst = Array::<f64>::read(dst_pts, "dst_pts", POINTS)?;
    let dst = points("dst_pts", dst.shape(), dst.data())?;
    let params = RansacParams {
        threshold: ransac_threshold.get("ransac_threshold", "a finite number > 0")?,
        max_iters: max_iters.get("max_iters", "an integer >= 1")?,
        confidence: confidence.get("confidence", "a number")?,
        seed: seed.get("seed", "an integer >= 0")?,
        refine_iters: if refine { 10 } else { 0 },
    };
    let fit = detached(py, None, || ransac_core(&src, &dst, &params))?;
    let (h, mask) = match fit {
        Some(f) => (f.h, f.inliers),
        None => (Homography::identity(), vec![false; src.len()]),
    };
    Ok((homography_to_py(py, &h), PyArray1::from_vec(py, mask)))
}

/// Options of the estimate, as the Python API names them.
fn estimate_params(
    ransac_threshold: Scalar<f64>,
    seed: Scalar<u64>,
    model: Scalar<String>,
) -> PyResult<EstimateParams> {
    let mut params = EstimateParams::default();
    params.ransac.threshold = ransac_threshold.get("ransac_threshold", "a finite number > 0")?;
    params.ransac.seed = seed.get("seed", "an integer >= 0")?;
    Ok(params.with_model(&model.get("model", "a string")?)?)
}

/// Homography between two height maps and its inlier ratio.
#[pyfunction]
#[pyo3(
    signature = (h0, h1, ransac_threshold=Scalar::Is(1.0), seed=Scalar::Is(0), model=Scalar::Is("homography".into())),
    text_signature = "(h0, h1, ransac_threshold=1.0, seed=0, model='homography')"
)]
fn estimate_homography<'py>(
    py: Python<'py>,
    h0: &Bound<'py, PyAny>,
    h1: &Bound<'py, PyAny>,
    ransac_threshold: Scalar<f64>,
    seed: Scalar<u64>,
    model: Scalar<String>,
) -> PyResult<(Bound<'py, PyArray2<f64>>, f64)> {
    const MAP: &str = "a uint8 height map of shape (X, Y)";
    let (h0, h1) = (
        Array::<u8>::read(h0, "h0", MAP)?,
        Array::<u8>::read(h1, "h1", MAP)?,
    );
    let (rows, cols) = map_size(h0.shape(), h1.shape())?;
    let params = estimate_params(ransac_threshold, seed, model)?;
    let (a, b) = (h0.data(), h1.data());
    let (h, ratio) = detached(py, None, || estimate_core(a, b, rows, cols, &params))?;
    Ok((homography_to_py(py, &h), ratio))
}

/// The coarse forecast `(steps, X, Y, Z)` of a history `(T, X, Y, Z)`, or `(B, steps, ...)`.
#[pyfunction]
#[pyo3(
    signature = (history, steps=Scalar::Is(4), motion=Scalar::Is("last-pair".into()), ego_motion=None, ransac_threshold=Scalar::Is(1.0), seed=Scalar::Is(0), threads=Scalar::Is(None), model=Scalar::Is("homography".into()), edge=Scalar::Is("free".into())),
    text_signature = "(history, steps=4, motion='last-pair', ego_motion=None, ransac_threshold=1.0, seed=0, threads=None, model='homography', edge='free')"
)]
#[allow(clippy::too_many_arguments)]
fn forecast<'py>(
    py: Python<'py>,
    history: &Bound<'py, PyAny>,
    steps: Scalar<usize>,
    motion: Scalar<String>,
    ego_motion: Option<&Bound<'py, PyAny>>,
    ransac_threshold: Scalar<f64>,
    seed: Scalar<u64>,
    threads: Scalar<Option<usize>>,
    model: Scalar<String>,
    edge: Scalar<String>,
) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    const HISTORY: &str = "a uint8 label array of shape (T, X, Y, Z) or (B, T, X, Y, Z)";
    const EGO: &str = "a float64 array of shape (steps, 3, 3) or (B, steps, 3, 3)";
    let history = Array::<u8>::read(history, "history", HISTORY)?;
    let shape = HistoryShape::of(history.shape())?;
    let ego = match Array::<f64>::optional(ego_motion, "ego_motion", EGO)? {
        Some(e) => Some(EgoMotion::from_array(e.shape(), e.data())?),
        None => None,
    };
    let threads = threads.get("threads", "None or an integer >= 1")?;
    let params = ForecastParams {
        steps: steps.get("steps", format_args!("an integer in 1..={MAX_STEPS}"))?,
        motion: Motion::parse(&motion.get("motion", "a string")?)?,
        estimate: estimate_params(ransac_threshold, seed, model)?,
        objects: Default::default(),
        edge: Edge::parse(&edge.get("edge", "a string")?)?,
        // one thread: the calling one (a one-thread pool would only move the work to a core
        // whose caches do not hold the input)
        parallel: threads != Some(1),
    };
    let job = Forecast::new(history.data(), shape, params, ego.as_ref())?;
    check_threads(threads)?;
    let threads = match threads {
        Some(1) => None,
        Some(n) if n > 1 && shape.sequences() == 1 => None, // one sequence: the calling thread
        other => other,
    };
    let out = empty_u8(py, &job.shape())?;
    {
        let mut writable = out
            .try_readwrite()
            .map_err(|e| PyRuntimeError::new_err(format!("output not writable: {e}")))?;
        let slice = writable
            .as_slice_mut()
            .map_err(|e| PyRuntimeError::new_err(format!("output not contiguous: {e}")))?;
        detached(py, threads, || job.run_into(slice))?;
    }
    Ok(out)
}

/// `numpy.empty(shape, uint8)`: memory the engine overwrites whole, so never zero-filled
/// (a zero fill of a batch's output cost as much as its warps).
fn empty_u8<'py>(py: Python<'py>, shape: &[usize]) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    let shape = PyTuple::new(py, shape)?;
    let array = py
        .import("numpy")?
        .getattr("empty")?
        .call1((shape, "uint8"))?;
    Ok(array.cast_into::<PyArrayDyn<u8>>()?)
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
    m.add_function(wrap_pyfunction!(fusion::fusion_forward_voxels, m)?)?;
    m.add_function(wrap_pyfunction!(fusion::fusion_backward_voxels, m)?)?;
    m.add_function(wrap_pyfunction!(losses::softmax_cross_entropy, m)?)?;
    m.add_function(wrap_pyfunction!(losses::lovasz_softmax, m)?)?;
    m.add_function(wrap_pyfunction!(lookup::lookup_grad, m)?)?;
    m.add_function(wrap_pyfunction!(rows::softmax_rows, m)?)?;
    m.add_function(wrap_pyfunction!(rows::argmax_rows, m)?)?;
    m.add_function(wrap_pyfunction!(scan::selective_scan_forward, m)?)?;
    m.add_function(wrap_pyfunction!(scan::selective_scan_backward, m)?)?;
    Ok(())
}
