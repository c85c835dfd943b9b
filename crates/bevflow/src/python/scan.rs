//! Bindings of the fused selective scan: float32 arrays in, float32 arrays out, the core
//! run without the GIL on the thread count torch uses.

use numpy::{PyArrayDyn, PyReadonlyArrayDyn};
use pyo3::prelude::*;

use super::{borrow, check_threads, contents, detached, to_py, Input};
use crate::scan::{scan_backward, scan_forward, ScanInputs, ScanShape};

const FORM: &str = "a float32 array";

/// The inputs, borrowed, and the scan's sizes (checked against every shape).
struct Arrays<'a> {
    shape: ScanShape,
    required: [Input<'a, f32>; 5],         // u, delta, A, B, C
    optional: [Option<Input<'a, f32>>; 3], // D, z, delta_bias
    softplus: bool,
}

impl Arrays<'_> {
    fn inputs(&self) -> ScanInputs<'_> {
        let [u, delta, a, b, c] = &self.required;
        let [d_skip, z, bias] = &self.optional;
        ScanInputs {
            d_skip: d_skip.as_ref().map(|x| &x.data[..]),
            z: z.as_ref().map(|x| &x.data[..]),
            delta_bias: bias.as_ref().map(|x| &x.data[..]),
            softplus: self.softplus,
            ..ScanInputs::new(self.shape, &u.data, &delta.data, &a.data, &b.data, &c.data)
        }
    }
}

const REQUIRED: [&str; 5] = ["u", "delta", "A", "B", "C"];
const OPTIONAL: [&str; 3] = ["D", "z", "delta_bias"];

/// The borrowed numpy arrays, which must outlive the [`Arrays`] read from them.
struct Held<'py> {
    required: [PyReadonlyArrayDyn<'py, f32>; 5],
    optional: [Option<PyReadonlyArrayDyn<'py, f32>>; 3],
}

fn hold<'py>(
    [u, delta, a, b, c]: [&Bound<'py, PyAny>; 5],
    [d, z, bias]: [Option<&Bound<'py, PyAny>>; 3],
) -> PyResult<Held<'py>> {
    let required = [
        borrow::<f32>(u, "u", FORM)?,
        borrow::<f32>(delta, "delta", FORM)?,
        borrow::<f32>(a, "A", FORM)?,
        borrow::<f32>(b, "B", FORM)?,
        borrow::<f32>(c, "C", FORM)?,
    ];
    let optional_array = |obj: Option<&Bound<'py, PyAny>>, name: &'static str| {
        obj.map(|o| borrow::<f32>(o, name, FORM)).transpose()
    };
    let optional = [
        optional_array(d, "D")?,
        optional_array(z, "z")?,
        optional_array(bias, "delta_bias")?,
    ];
    Ok(Held { required, optional })
}

fn read<'a>(held: &'a Held<'_>, softplus: bool) -> PyResult<Arrays<'a>> {
    let [u, delta, a, b, c] = &held.required;
    let required = [
        contents(u)?,
        contents(delta)?,
        contents(a)?,
        contents(b)?,
        contents(c)?,
    ];
    let shape = ScanShape::of(&required[0].shape, &required[2].shape, &required[3].shape)?;
    for (name, input) in REQUIRED.iter().zip(&required) {
        shape.check_dims(name, &input.shape)?;
    }
    let mut optional = [None, None, None];
    for ((slot, name), array) in optional.iter_mut().zip(OPTIONAL).zip(&held.optional) {
        if let Some(array) = array {
            let input = contents(array)?;
            shape.check_dims(name, &input.shape)?;
            *slot = Some(input);
        }
    }
    Ok(Arrays {
        shape,
        required,
        optional,
        softplus,
    })
}

/// Whether to spread the work over a pool of `threads`.
fn parallel(threads: Option<usize>) -> PyResult<bool> {
    check_threads(threads)?;
    Ok(threads.is_some_and(|n| n > 1))
}

type Forward<'py> = (Bound<'py, PyArrayDyn<f32>>, Bound<'py, PyArrayDyn<f32>>);

/// `y` `(B, L, D)` of the scan and its last state `(B, D, N)`.
#[pyfunction]
#[pyo3(signature = (u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=false, threads=None))]
#[allow(non_snake_case, clippy::too_many_arguments)]
pub(crate) fn selective_scan_forward<'py>(
    py: Python<'py>,
    u: &Bound<'py, PyAny>,
    delta: &Bound<'py, PyAny>,
    A: &Bound<'py, PyAny>,
    B: &Bound<'py, PyAny>,
    C: &Bound<'py, PyAny>,
    D: Option<&Bound<'py, PyAny>>,
    z: Option<&Bound<'py, PyAny>>,
    delta_bias: Option<&Bound<'py, PyAny>>,
    delta_softplus: bool,
    threads: Option<usize>,
) -> PyResult<Forward<'py>> {
    let held = hold([u, delta, A, B, C], [D, z, delta_bias])?;
    let arrays = read(&held, delta_softplus)?;
    let parallel = parallel(threads)?;
    let s = arrays.shape;
    let (y, last) = detached(py, threads.filter(|_| parallel), || {
        let mut y = crate::error::filled_vec("u", s.expected_len("y"), 0.0)?;
        let mut last = crate::error::filled_vec("u", s.expected_len("last_state"), 0.0)?;
        scan_forward(&arrays.inputs(), parallel, &mut y, Some(&mut last))?;
        Ok((y, last))
    })?;
    Ok((
        to_py(py, s.dims("y"), y)?,
        to_py(py, s.dims("last_state"), last)?,
    ))
}

type Grad<'py> = Bound<'py, PyArrayDyn<f32>>;
type Backward<'py> = ([Grad<'py>; 5], [Option<Grad<'py>>; 3]);

/// Gradients `(u, delta, A, B, C)` and `(D, z, delta_bias)` (None where not given) of the
/// scan, given those of `y` and of the last state.
#[pyfunction]
#[pyo3(signature = (u, delta, A, B, C, grad_y, D=None, z=None, delta_bias=None, delta_softplus=false, grad_last=None, threads=None))]
#[allow(non_snake_case, clippy::too_many_arguments)]
pub(crate) fn selective_scan_backward<'py>(
    py: Python<'py>,
    u: &Bound<'py, PyAny>,
    delta: &Bound<'py, PyAny>,
    A: &Bound<'py, PyAny>,
    B: &Bound<'py, PyAny>,
    C: &Bound<'py, PyAny>,
    grad_y: &Bound<'py, PyAny>,
    D: Option<&Bound<'py, PyAny>>,
    z: Option<&Bound<'py, PyAny>>,
    delta_bias: Option<&Bound<'py, PyAny>>,
    delta_softplus: bool,
    grad_last: Option<&Bound<'py, PyAny>>,
    threads: Option<usize>,
) -> PyResult<Backward<'py>> {
    let held = hold([u, delta, A, B, C], [D, z, delta_bias])?;
    let arrays = read(&held, delta_softplus)?;
    let s = arrays.shape;
    let grad_y_array = borrow::<f32>(grad_y, "grad_y", FORM)?;
    let gy = contents(&grad_y_array)?;
    s.check_dims("grad_y", &gy.shape)?;
    let last_array = grad_last
        .map(|obj| borrow::<f32>(obj, "grad_last", FORM))
        .transpose()?;
    let g_last = last_array.as_ref().map(contents).transpose()?;
    if let Some(g) = &g_last {
        s.check_dims("grad_last", &g.shape)?;
    }
    let parallel = parallel(threads)?;
    let g = detached(py, threads.filter(|_| parallel), || {
        let g_last = g_last.as_ref().map(|g| &g.data[..]);
        scan_backward(&arrays.inputs(), &gy.data, g_last, parallel)
    })?;
    let optional = |name: &str, grad: Vec<f32>| -> PyResult<Option<Grad<'py>>> {
        match grad.is_empty() {
            true => Ok(None),
            false => Ok(Some(to_py(py, s.dims(name), grad)?)),
        }
    };
    Ok((
        [
            to_py(py, s.dims("u"), g.u)?,
            to_py(py, s.dims("delta"), g.delta)?,
            to_py(py, s.dims("A"), g.a)?,
            to_py(py, s.dims("B"), g.b)?,
            to_py(py, s.dims("C"), g.c)?,
        ],
        [
            optional("D", g.d_skip)?,
            optional("z", g.z)?,
            optional("delta_bias", g.delta_bias)?,
        ],
    ))
}
