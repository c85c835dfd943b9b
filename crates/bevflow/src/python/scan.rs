//! Bindings of the fused selective scan: float32 arrays in, float32 arrays out, the core
//! run without the GIL on the thread count torch uses.

use numpy::PyArrayDyn;
use pyo3::prelude::*;

use super::{detached, to_py, Array};
use crate::scan::{scan_backward, scan_forward, ScanInputs, ScanShape};
use crate::threads::check_threads;

const FORM: &str = "a float32 array";

/// The inputs, borrowed, and the scan's sizes (checked against every shape).
struct Arrays<'py> {
    shape: ScanShape,
    required: [Array<'py, f32>; 5],         // u, delta, A, B, C
    optional: [Option<Array<'py, f32>>; 3], // D, z, delta_bias
    softplus: bool,
}

impl Arrays<'_> {
    fn inputs(&self) -> ScanInputs<'_> {
        let [u, delta, a, b, c] = &self.required;
        let [d_skip, z, bias] = &self.optional;
        ScanInputs {
            d_skip: d_skip.as_ref().map(Array::data),
            z: z.as_ref().map(Array::data),
            delta_bias: bias.as_ref().map(Array::data),
            softplus: self.softplus,
            ..ScanInputs::new(
                self.shape,
                u.data(),
                delta.data(),
                a.data(),
                b.data(),
                c.data(),
            )
        }
    }
}

fn read<'py>(
    [u, delta, a, b, c]: [&Bound<'py, PyAny>; 5],
    [d, z, bias]: [Option<&Bound<'py, PyAny>>; 3],
    softplus: bool,
) -> PyResult<Arrays<'py>> {
    let required = [
        Array::read(u, "u", FORM)?,
        Array::read(delta, "delta", FORM)?,
        Array::read(a, "A", FORM)?,
        Array::read(b, "B", FORM)?,
        Array::read(c, "C", FORM)?,
    ];
    let optional = [
        Array::optional(d, "D", FORM)?,
        Array::optional(z, "z", FORM)?,
        Array::optional(bias, "delta_bias", FORM)?,
    ];
    let shape = ScanShape::of_inputs(
        required.each_ref().map(Array::shape),
        optional.each_ref().map(|x| x.as_ref().map(Array::shape)),
    )?;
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

type Forward<'py> = (
    Bound<'py, PyArrayDyn<f32>>,
    Option<Bound<'py, PyArrayDyn<f32>>>,
);

/// `y` `(B, L, D)` of the scan and its last state `(B, D, N)` (None unless
/// `return_last_state`).
#[pyfunction]
#[pyo3(signature = (u, delta, A, B, C, D=None, z=None, delta_bias=None, delta_softplus=false, return_last_state=true, threads=None))]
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
    return_last_state: bool,
    threads: Option<usize>,
) -> PyResult<Forward<'py>> {
    let arrays = read([u, delta, A, B, C], [D, z, delta_bias], delta_softplus)?;
    let parallel = parallel(threads)?;
    let (s, inputs) = (arrays.shape, arrays.inputs());
    let (y, last) = detached(py, threads.filter(|_| parallel), || {
        let mut y = crate::error::filled_vec("u", s.expected_len("y"), 0.0)?;
        let mut last = match return_last_state {
            true => Some(crate::error::filled_vec(
                "u",
                s.expected_len("last_state"),
                0.0,
            )?),
            false => None,
        };
        scan_forward(&inputs, parallel, &mut y, last.as_deref_mut())?;
        Ok((y, last))
    })?;
    let last = match last {
        Some(last) => Some(to_py(py, &s.dims("last_state"), last)?),
        None => None,
    };
    Ok((to_py(py, &s.dims("y"), y)?, last))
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
    let arrays = read([u, delta, A, B, C], [D, z, delta_bias], delta_softplus)?;
    let (s, inputs) = (arrays.shape, arrays.inputs());
    let gy = Array::<f32>::read(grad_y, "grad_y", FORM)?;
    s.check_dims("grad_y", gy.shape())?;
    let g_last = Array::<f32>::optional(grad_last, "grad_last", FORM)?;
    if let Some(g) = &g_last {
        s.check_dims("grad_last", g.shape())?;
    }
    let parallel = parallel(threads)?;
    let (gy, g_last) = (gy.data(), g_last.as_ref().map(Array::data));
    let g = detached(py, threads.filter(|_| parallel), || {
        scan_backward(&inputs, gy, g_last, parallel)
    })?;
    let optional = |name: &str, grad: Vec<f32>| -> PyResult<Option<Grad<'py>>> {
        match grad.is_empty() {
            true => Ok(None),
            false => Ok(Some(to_py(py, &s.dims(name), grad)?)),
        }
    };
    Ok((
        [
            to_py(py, &s.dims("u"), g.u)?,
            to_py(py, &s.dims("delta"), g.delta)?,
            to_py(py, &s.dims("A"), g.a)?,
            to_py(py, &s.dims("B"), g.b)?,
            to_py(py, &s.dims("C"), g.c)?,
        ],
        [
            optional("D", g.d_skip)?,
            optional("z", g.z)?,
            optional("delta_bias", g.delta_bias)?,
        ],
    ))
}
