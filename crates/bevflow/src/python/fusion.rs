//! Bindings of Quality Fusion's per-voxel coarse fusion: arrays in, arrays out, the core run
//! without the GIL on the thread count torch uses.

use numpy::PyArrayDyn;
use pyo3::prelude::*;

use super::{detached, to_py, Array};
use crate::fusion::{fusion_backward, fusion_forward, FusionInputs, FusionShape};
use crate::threads::check_threads;

const FLOATS: &str = "a float32 array";
const LABELS: &str = "an int64 array";

/// The arrays of a call, borrowed, and their sizes.
struct Arrays<'py> {
    shape: FusionShape,
    floats: [Array<'py, f32>; 6], // probs, trust, gate_table, alpha, pair, embed
    labels: [Array<'py, i64>; 3], // bev, vq, horizon
    gate_init: f32,
}

impl Arrays<'_> {
    fn inputs(&self) -> FusionInputs<'_> {
        let [probs, trust, gate_table, alpha, pair, embed] = &self.floats;
        let [bev, vq, horizon] = &self.labels;
        FusionInputs {
            shape: self.shape,
            probs: probs.data(),
            bev: bev.data(),
            vq: vq.data(),
            horizon: horizon.data(),
            trust: trust.data(),
            gate_table: gate_table.data(),
            alpha: alpha.data(),
            pair: pair.data(),
            embed: embed.data(),
            gate_init: self.gate_init,
        }
    }
}

fn read<'py>(
    [probs, bev, vq, horizon, trust, gate_table, alpha, pair, embed]: [&Bound<'py, PyAny>; 9],
    gate_init: f32,
) -> PyResult<Arrays<'py>> {
    let floats = [
        Array::read(probs, "probs", FLOATS)?,
        Array::read(trust, "trust", FLOATS)?,
        Array::read(gate_table, "gate_table", FLOATS)?,
        Array::read(alpha, "alpha", FLOATS)?,
        Array::read(pair, "pair", FLOATS)?,
        Array::read(embed, "embed", FLOATS)?,
    ];
    let labels = [
        Array::read(bev, "bev", LABELS)?,
        Array::read(vq, "vq", LABELS)?,
        Array::read(horizon, "horizon", LABELS)?,
    ];
    let [p, t, g, a, pr, e] = floats.each_ref().map(Array::shape);
    let [b, v, h] = labels.each_ref().map(Array::shape);
    let shape = FusionShape::of_arrays([p, b, v, h, t, g, a, pr, e])?;
    Ok(Arrays {
        shape,
        floats,
        labels,
        gate_init,
    })
}

type Out<'py> = Bound<'py, PyArrayDyn<f32>>;

/// `(fused, embedding, gates)` of every voxel: `(N, P, Z, 2)`, `(N, P, Z, D)`, `(N, P, Z, 2)`.
#[pyfunction]
#[pyo3(signature = (probs, bev, vq, horizon, trust, gate_table, alpha, pair, embed, gate_init, threads=None))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn fusion_forward_voxels<'py>(
    py: Python<'py>,
    probs: &Bound<'py, PyAny>,
    bev: &Bound<'py, PyAny>,
    vq: &Bound<'py, PyAny>,
    horizon: &Bound<'py, PyAny>,
    trust: &Bound<'py, PyAny>,
    gate_table: &Bound<'py, PyAny>,
    alpha: &Bound<'py, PyAny>,
    pair: &Bound<'py, PyAny>,
    embed: &Bound<'py, PyAny>,
    gate_init: f32,
    threads: Option<usize>,
) -> PyResult<(Out<'py>, Out<'py>, Out<'py>)> {
    let arrays = read(
        [
            probs, bev, vq, horizon, trust, gate_table, alpha, pair, embed,
        ],
        gate_init,
    )?;
    check_threads(threads)?;
    let parallel = threads.is_some_and(|n| n > 1);
    let (s, inputs) = (arrays.shape, arrays.inputs());
    let out = detached(py, threads.filter(|_| parallel), || {
        fusion_forward(&inputs, parallel)
    })?;
    let voxels = [s.maps, s.columns, s.heights];
    let two = [voxels[0], voxels[1], voxels[2], 2];
    Ok((
        to_py(py, &two, out.fused)?,
        to_py(
            py,
            &[voxels[0], voxels[1], voxels[2], s.embed],
            out.embedding,
        )?,
        to_py(py, &two, out.gates)?,
    ))
}

/// Gradients `(gate_table, alpha, pair, embed)` given those of `fused` and `embedding`, with
/// the `gates` the forward returned.
#[pyfunction]
#[pyo3(signature = (probs, bev, vq, horizon, trust, gate_table, alpha, pair, embed, gate_init, gates, grad_fused, grad_embedding, threads=None))]
#[allow(clippy::too_many_arguments)]
pub(crate) fn fusion_backward_voxels<'py>(
    py: Python<'py>,
    probs: &Bound<'py, PyAny>,
    bev: &Bound<'py, PyAny>,
    vq: &Bound<'py, PyAny>,
    horizon: &Bound<'py, PyAny>,
    trust: &Bound<'py, PyAny>,
    gate_table: &Bound<'py, PyAny>,
    alpha: &Bound<'py, PyAny>,
    pair: &Bound<'py, PyAny>,
    embed: &Bound<'py, PyAny>,
    gate_init: f32,
    gates: &Bound<'py, PyAny>,
    grad_fused: &Bound<'py, PyAny>,
    grad_embedding: &Bound<'py, PyAny>,
    threads: Option<usize>,
) -> PyResult<(Out<'py>, Out<'py>, Out<'py>, Out<'py>)> {
    let arrays = read(
        [
            probs, bev, vq, horizon, trust, gate_table, alpha, pair, embed,
        ],
        gate_init,
    )?;
    let gates = Array::<f32>::read(gates, "gates", FLOATS)?;
    let grad_fused = Array::<f32>::read(grad_fused, "grad_fused", FLOATS)?;
    let grad_embedding = Array::<f32>::read(grad_embedding, "grad_embedding", FLOATS)?;
    check_threads(threads)?;
    let parallel = threads.is_some_and(|n| n > 1);
    let inputs = arrays.inputs();
    let (g, gf, ge) = (gates.data(), grad_fused.data(), grad_embedding.data());
    let grads = detached(py, threads.filter(|_| parallel), || {
        fusion_backward(&inputs, g, gf, ge, parallel)
    })?;
    let [_, _, table, alpha, pair, embed] = arrays.floats.each_ref().map(Array::shape);
    Ok((
        to_py(py, table, grads.gate_table)?,
        to_py(py, alpha, grads.alpha)?,
        to_py(py, pair, grads.pair)?,
        to_py(py, embed, grads.embed)?,
    ))
}
