//! Fused selective scan (the state-space recurrence of Mamba) on the CPU, forward and
//! backward, for the learned half of FSF-Net: one pass over the sequence, the states kept in
//! registers, where the PyTorch forms materialise `(B, D, L, N)` tensors.
//!
//! Per batch element `b`, channel `d` (reading group `g = d / (D / G)`) and state `n`:
//!
//! ```text
//! x[t, d, n] = exp(delta[t, d] * A[d, n]) * x[t - 1, d, n] + delta[t, d] * u[t, d] * B[t, g, n]
//! y[t, d]    = sum_n C[t, g, n] * x[t, d, n]                              (x[-1] = 0)
//! ```
//!
//! Layouts, all `f32`, C order, channels last as a Mamba block holds them: `u`, `delta`, `y`
//! are `(B, L, D)`; `A` is `(D, N)`; `B`, `C` are `(B, L, G, N)`; the last state is
//! `(B, D, N)`. `delta` is the step size after any bias and softplus; the skip term `D u` and
//! the gate `silu(z)` are left to the caller (element-wise, cheap there). Blocks of [`W`]
//! channels run in vector lanes; batch elements run in parallel.
//!
//! The backward recomputes the states (nothing but the inputs is kept between the passes,
//! as in the fused CUDA kernel of `mamba_ssm`) and runs the recurrence in reverse:
//! `gx[t] = C[t] gy[t] + exp(delta[t + 1] A) gx[t + 1]`, from which every input's gradient
//! is a sum over `t`, `n` or the channels of a group.

use rayon::prelude::*;

use crate::error::{filled_vec, InputError, Result};
use crate::simd::vectorized;
use crate::vmath;

/// Sizes of one scan: batch `B`, channels `D`, length `L`, state `N`, groups `G` of `B`/`C`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ScanShape {
    pub batch: usize,
    pub dim: usize,
    pub len: usize,
    pub state: usize,
    pub groups: usize,
}

impl ScanShape {
    /// Channels per group.
    fn per_group(&self) -> usize {
        self.dim / self.groups
    }

    /// Checks the sizes and the lengths of the inputs `(name, length)`.
    fn check(&self, inputs: &[(&'static str, usize)]) -> Result<()> {
        let s = *self;
        if s.batch == 0 || s.dim == 0 || s.len == 0 || s.state == 0 {
            return Err(InputError::new(
                "u",
                format!("expected non-empty sizes, got {s:?}"),
            ));
        }
        if s.groups == 0 || !s.dim.is_multiple_of(s.groups) {
            return Err(InputError::new(
                "B",
                format!("the groups G = {} must divide dim = {}", s.groups, s.dim),
            ));
        }
        for &(name, found) in inputs {
            let expected = self.expected_len(name);
            if expected != Some(found) {
                return Err(InputError::new(
                    name,
                    format!(
                        "expected {} = {expected:?} values for {s:?}, got {found}",
                        self.form(name)
                    ),
                ));
            }
        }
        Ok(())
    }

    /// The sizes read off the shapes of `u` `(B, L, D)`, `A` `(D, N)` and `B` `(B, L, G, N)`.
    pub fn of(u: &[usize], a: &[usize], b: &[usize]) -> Result<ScanShape> {
        let [batch, len, dim] = *u else {
            return Err(InputError::new(
                "u",
                format!("expected (B, L, D), got shape {u:?}"),
            ));
        };
        let [_, state] = *a else {
            return Err(InputError::new(
                "A",
                format!("expected (D, N), got shape {a:?}"),
            ));
        };
        let [_, _, groups, _] = *b else {
            return Err(InputError::new(
                "B",
                format!("expected (B, L, G, N), got shape {b:?}"),
            ));
        };
        let shape = ScanShape {
            batch,
            dim,
            len,
            state,
            groups,
        };
        shape.check(&[])?;
        Ok(shape)
    }

    /// The sizes read off the shapes of the inputs `u`, `delta`, `A`, `B`, `C` and, where
    /// given, `D`, `z`, `delta_bias`, each shape checked against them.
    pub fn of_inputs(required: [&[usize]; 5], optional: [Option<&[usize]>; 3]) -> Result<Self> {
        let [u, _, a, b, _] = required;
        let shape = Self::of(u, a, b)?;
        for (name, dims) in ["u", "delta", "A", "B", "C"].into_iter().zip(required) {
            shape.check_dims(name, dims)?;
        }
        for (name, dims) in ["D", "z", "delta_bias"].into_iter().zip(optional) {
            if let Some(dims) = dims {
                shape.check_dims(name, dims)?;
            }
        }
        Ok(shape)
    }

    /// Checks that the array `name` has the shape this scan needs.
    pub fn check_dims(&self, name: &'static str, found: &[usize]) -> Result<()> {
        let expected = self.dims(name);
        if found != expected {
            return Err(InputError::new(
                name,
                format!(
                    "expected {} = {expected:?}, got shape {found:?}",
                    self.form(name)
                ),
            ));
        }
        Ok(())
    }

    fn form(&self, name: &str) -> &'static str {
        match name {
            "A" | "grad_A" => "(D, N)",
            "D" | "delta_bias" => "(D,)",
            "B" | "C" | "grad_B" | "grad_C" => "(B, L, G, N)",
            "last_state" | "grad_last" => "(B, D, N)",
            _ => "(B, L, D)",
        }
    }

    /// The shape of the array `name`.
    pub fn dims(&self, name: &str) -> Vec<usize> {
        let s = *self;
        match self.form(name) {
            "(D, N)" => vec![s.dim, s.state],
            "(D,)" => vec![s.dim],
            "(B, L, G, N)" => vec![s.batch, s.len, s.groups, s.state],
            "(B, D, N)" => vec![s.batch, s.dim, s.state],
            _ => vec![s.batch, s.len, s.dim],
        }
    }

    /// The number of values of the array `name` (`None` past `usize::MAX`).
    pub fn expected_len(&self, name: &str) -> Option<usize> {
        self.dims(name)
            .into_iter()
            .try_fold(1usize, |n, d| n.checked_mul(d))
    }
}

/// The inputs of a scan, borrowed. `delta_bias`, `d_skip` `(D,)` and `z` `(B, L, D)` are
/// optional; the output is `y = (sum_n C x + d_skip u) * silu(z)` with the step size
/// `softplus(delta + delta_bias)` when `softplus` (else `delta + delta_bias`).
#[derive(Debug, Clone, Copy)]
pub struct ScanInputs<'a> {
    pub shape: ScanShape,
    pub u: &'a [f32],
    pub delta: &'a [f32],
    pub a: &'a [f32],
    pub b: &'a [f32],
    pub c: &'a [f32],
    pub d_skip: Option<&'a [f32]>,
    pub z: Option<&'a [f32]>,
    pub delta_bias: Option<&'a [f32]>,
    pub softplus: bool,
}

impl<'a> ScanInputs<'a> {
    /// The core inputs, with no bias, skip, gate or softplus.
    pub fn new(
        shape: ScanShape,
        u: &'a [f32],
        delta: &'a [f32],
        a: &'a [f32],
        b: &'a [f32],
        c: &'a [f32],
    ) -> Self {
        ScanInputs {
            shape,
            u,
            delta,
            a,
            b,
            c,
            d_skip: None,
            z: None,
            delta_bias: None,
            softplus: false,
        }
    }

    fn check(&self) -> Result<()> {
        let mut lengths = vec![
            ("u", self.u.len()),
            ("delta", self.delta.len()),
            ("A", self.a.len()),
            ("B", self.b.len()),
            ("C", self.c.len()),
        ];
        let optional = [
            ("D", self.d_skip),
            ("z", self.z),
            ("delta_bias", self.delta_bias),
        ];
        lengths.extend(
            optional
                .iter()
                .filter_map(|(n, x)| x.map(|x| (*n, x.len()))),
        );
        self.shape.check(&lengths)
    }
}

/// Gradients of a scan, in the layouts of its inputs; those of the optional inputs are
/// empty where the input was not given.
#[derive(Debug, Clone, PartialEq)]
pub struct ScanGrads {
    pub u: Vec<f32>,
    pub delta: Vec<f32>,
    pub a: Vec<f32>,
    pub b: Vec<f32>,
    pub c: Vec<f32>,
    pub d_skip: Vec<f32>,
    pub z: Vec<f32>,
    pub delta_bias: Vec<f32>,
}

/// Channels scanned together, one per vector lane (a 512-bit register of `f32`, or two of
/// 256 bits): the recurrence of each channel is independent, so a block of them needs no
/// sums across lanes in the forward pass.
const W: usize = 16;

/// One value per channel of a block.
type Lanes = [f32; W];

/// `src[..valid]` into lanes, zeros after (a zero `u` and step size keep a lane's state 0).
#[inline(always)]
fn lanes(src: &[f32], valid: usize) -> Lanes {
    let mut out = [0.0; W];
    match src.first_chunk::<W>() {
        Some(full) if valid == W => out = *full, // a fixed-size copy, not a memcpy call
        _ => out[..valid].copy_from_slice(&src[..valid]),
    }
    out
}

/// `lanes[..valid]` into `dst`.
#[inline(always)]
fn store(dst: &mut [f32], lanes: &Lanes, valid: usize) {
    match dst.first_chunk_mut::<W>() {
        Some(full) if valid == W => *full = *lanes,
        _ => dst[..valid].copy_from_slice(&lanes[..valid]),
    }
}

/// Sum of the lanes, in a fixed tree order (the same result at every thread count).
#[inline(always)]
fn lane_sum(mut v: Lanes) -> f32 {
    let mut width = W / 2;
    while width > 0 {
        for i in 0..width {
            v[i] += v[i + width];
        }
        width /= 2;
    }
    v[0]
}

/// State sizes with a kernel compiled for them (the loops over `N` unrolled); other sizes
/// take the general kernel, `N = 0`.
macro_rules! by_state_size {
    ($state:expr, $kernel:ident ($($arg:expr),*)) => {
        match $state {
            4 => $kernel::<4>($($arg),*),
            8 => $kernel::<8>($($arg),*),
            16 => $kernel::<16>($($arg),*),
            32 => $kernel::<32>($($arg),*),
            _ => $kernel::<0>($($arg),*),
        }
    };
}

/// `N` when compiled for it, else the run-time size `n`.
#[inline(always)]
fn size<const N: usize>(n: usize) -> usize {
    if N == 0 {
        n
    } else {
        N
    }
}

/// A block of at most [`W`] channels `d0..d0 + valid` of one group of one batch element,
/// with its per-channel parameters as lanes (zeros past `valid`).
#[derive(Clone)]
struct Block {
    batch: usize,
    group: usize,
    d0: usize,
    valid: usize,
    a: Vec<Lanes>, // (N,)
    d_skip: Lanes,
}

/// The blocks of one batch element, group by group (the same for every batch element, so
/// made once per call; `batch` is set per use).
fn blocks(inputs: &ScanInputs<'_>) -> Vec<Block> {
    let s = inputs.shape;
    let per_group = s.per_group();
    let mut out = Vec::new();
    for group in 0..s.groups {
        for offset in (0..per_group).step_by(W) {
            let (d0, valid) = (group * per_group + offset, W.min(per_group - offset));
            let channel =
                |v: Option<&[f32]>| -> Lanes { v.map_or([0.0; W], |v| lanes(&v[d0..], valid)) };
            let a = (0..s.state)
                .map(|n| {
                    std::array::from_fn(|w| match w < valid {
                        true => inputs.a[(d0 + w) * s.state + n],
                        false => 0.0,
                    })
                })
                .collect();
            out.push(Block {
                batch: 0,
                group,
                d0,
                valid,
                a,
                d_skip: channel(inputs.d_skip),
            });
        }
    }
    out
}

/// Batch elements per parallel task: enough state-steps `L * D * N` that handing a task to
/// a thread never costs more than its work (a Mamba over many short sequences has batches
/// of thousands of tiny ones).
fn batches_per_task(s: ScanShape) -> usize {
    const TASK_WORK: usize = 1 << 16;
    TASK_WORK.div_ceil(s.len * s.dim * s.state).max(1)
}

/// The element-wise parts of a scan, `(B, L, D)` each, computed in flat passes before the
/// recurrence (loops of one function over contiguous memory vectorise fully; inside the
/// recurrence they would not): the step size, `silu(z)` (empty without `z`), and for the
/// backward the derivatives of both (empty when not asked for, or without softplus / `z`).
struct Steps {
    dt: Vec<f32>,
    gate: Vec<f32>,
    dt_slope: Vec<f32>,
    gate_slope: Vec<f32>,
}

/// [`Steps`] of `inputs`, with the derivatives when `slopes`.
fn steps(inputs: &ScanInputs<'_>, slopes: bool, parallel: bool) -> Result<Steps> {
    let len = inputs.shape.expected_len("delta");
    let computed = |pass: Pass, wanted: bool| -> Result<Vec<f32>> {
        if !wanted {
            return Ok(Vec::new());
        }
        let mut out = filled_vec("delta", len, 0.0)?;
        run_pass(pass, inputs, parallel, &mut out);
        Ok(out)
    };
    let gated = inputs.z.is_some();
    Ok(Steps {
        dt: computed(Pass::Step, true)?,
        gate: computed(Pass::Gate, gated)?,
        dt_slope: computed(Pass::StepSlope, slopes && inputs.softplus)?,
        gate_slope: computed(Pass::GateSlope, slopes && gated)?,
    })
}

/// The element-wise passes of [`Steps`].
#[derive(Clone, Copy)]
enum Pass {
    Step,
    StepSlope,
    Gate,
    GateSlope,
}

/// `pass` over `out`, rows of `D` values, in parallel chunks of rows when `parallel`.
fn run_pass(pass: Pass, inputs: &ScanInputs<'_>, parallel: bool, out: &mut [f32]) {
    const CHUNK: usize = 1 << 14; // values per parallel task
    let dim = inputs.shape.dim;
    let zeros = vec![0.0; dim];
    let bias = inputs.delta_bias.unwrap_or(&zeros);
    let per_chunk = CHUNK.div_ceil(dim);
    let work = |(chunk, out): (usize, &mut [f32])| {
        vectorized(
            #[inline(always)]
            || pass_rows(pass, inputs, bias, chunk * per_chunk * dim, out),
        )
    };
    if parallel {
        out.par_chunks_mut(per_chunk * dim)
            .enumerate()
            .for_each(work);
    } else {
        out.chunks_mut(per_chunk * dim).enumerate().for_each(work);
    }
}

/// `pass` over the rows of `out`, which start at value `at` of `(B, L, D)`.
#[inline(always)]
fn pass_rows(pass: Pass, inputs: &ScanInputs<'_>, bias: &[f32], at: usize, out: &mut [f32]) {
    let dim = inputs.shape.dim;
    let z = inputs.z.unwrap_or(&[]);
    for (i, out) in out.chunks_exact_mut(dim).enumerate() {
        let row = at + i * dim;
        match pass {
            Pass::Step | Pass::StepSlope => {
                let delta = &inputs.delta[row..][..dim];
                for ((o, &d), &b) in out.iter_mut().zip(delta).zip(bias) {
                    *o = d + b;
                }
                // plain loops: a `for_each` closure would be compiled outside the vectorised
                // function, for the baseline instruction set
                match (pass, inputs.softplus) {
                    (Pass::StepSlope, _) => {
                        for x in out.iter_mut() {
                            *x = vmath::sigmoid(*x);
                        }
                    }
                    (_, true) => {
                        for x in out.iter_mut() {
                            *x = vmath::softplus(*x);
                        }
                    }
                    _ => {}
                }
            }
            Pass::Gate => {
                for (o, &z) in out.iter_mut().zip(&z[row..][..dim]) {
                    *o = z * vmath::sigmoid(z);
                }
            }
            Pass::GateSlope => {
                for (o, &z) in out.iter_mut().zip(&z[row..][..dim]) {
                    let sigmoid = vmath::sigmoid(z);
                    *o = sigmoid * (1.0 + z * (1.0 - sigmoid));
                }
            }
        }
    }
}

/// One step's inputs of a block from its rows at `row`: the step size, `u` and the gate
/// (ones without `z`).
#[inline(always)]
fn step_inputs(
    inputs: &ScanInputs<'_>,
    steps: &Steps,
    block: &Block,
    row: usize,
) -> (Lanes, Lanes, Lanes) {
    let dt = lanes(&steps.dt[row..], block.valid);
    let u = lanes(&inputs.u[row..], block.valid);
    let gate = match steps.gate.is_empty() {
        true => [1.0; W],
        false => lanes(&steps.gate[row..], block.valid),
    };
    (dt, u, gate)
}

/// What one forward pass over a block keeps, for the backward: per step the states and
/// decays `(N,)` lanes and the output before the gate (lanes).
struct Trace<'a> {
    states: &'a mut [Lanes],  // (L, N)
    decays: &'a mut [Lanes],  // (L, N)
    ungated: &'a mut [Lanes], // (L,)
}

/// The recurrence over one block from a zero state, which ends in `x` `(N,)` lanes; `y`
/// `(L, D)` of the block's batch element receives its output when given.
#[inline(always)]
fn forward_block<const N: usize>(
    inputs: &ScanInputs<'_>,
    steps: &Steps,
    block: &Block,
    x: &mut [Lanes],
    mut y: Option<&mut [f32]>,
    mut trace: Option<Trace<'_>>,
) {
    let s = inputs.shape;
    let n = size::<N>(s.state);
    let (a, x) = (&block.a[..n], &mut x[..n]);
    x.fill([0.0; W]);
    for t in 0..s.len {
        let row = (block.batch * s.len + t) * s.dim + block.d0;
        let (dt, u, gate) = step_inputs(inputs, steps, block, row);
        let du: Lanes = std::array::from_fn(|w| dt[w] * u[w]);
        let bc = ((block.batch * s.len + t) * s.groups + block.group) * n;
        let (b, c) = (&inputs.b[bc..][..n], &inputs.c[bc..][..n]);
        let mut out: Lanes = std::array::from_fn(|w| block.d_skip[w] * u[w]);
        match trace.as_mut() {
            Some(trace) => {
                let decays = &mut trace.decays[t * n..][..n];
                let states = &mut trace.states[t * n..][..n];
                for k in 0..n {
                    for w in 0..W {
                        decays[k][w] = vmath::exp(dt[w] * a[k][w]);
                        x[k][w] = decays[k][w] * x[k][w] + du[w] * b[k];
                        states[k][w] = x[k][w]; // stored in the loop: no memcpy call per step
                        out[w] += c[k] * x[k][w];
                    }
                }
                trace.ungated[t] = out;
            }
            None => {
                for k in 0..n {
                    for w in 0..W {
                        x[k][w] = vmath::exp(dt[w] * a[k][w]) * x[k][w] + du[w] * b[k];
                        out[w] += c[k] * x[k][w];
                    }
                }
            }
        }
        if let Some(y) = y.as_deref_mut() {
            let out: Lanes = std::array::from_fn(|w| out[w] * gate[w]);
            store(&mut y[t * s.dim + block.d0..], &out, block.valid);
        }
    }
}

/// Forward scan: `y` `(B, L, D)` and, when given, the last state `(B, D, N)` (a caller that
/// does not want it saves its writes: a quarter of the work on sequences of a few steps).
/// Batch elements run in parallel on the current rayon pool when `parallel`.
pub fn scan_forward(
    inputs: &ScanInputs<'_>,
    parallel: bool,
    y: &mut [f32],
    last_state: Option<&mut [f32]>,
) -> Result<()> {
    inputs.check()?;
    let s = inputs.shape;
    s.check(&[("y", y.len())])?;
    if let Some(last) = &last_state {
        s.check(&[("last_state", last.len())])?;
    }
    let steps = steps(inputs, false, parallel)?;
    by_state_size!(
        s.state,
        forward_batches(inputs, &steps, parallel, y, last_state)
    );
    Ok(())
}

/// The rows of `y` and the states of `last` (when given) of one task's batch elements.
type ForwardTask<'a> = (&'a mut [f32], Option<&'a mut [f32]>);

fn forward_batches<const N: usize>(
    inputs: &ScanInputs<'_>,
    steps: &Steps,
    parallel: bool,
    y: &mut [f32],
    last: Option<&mut [f32]>,
) {
    let s = inputs.shape;
    let blocks = blocks(inputs);
    let per_task = batches_per_task(s);
    let work = |(task, (y, mut last)): (usize, ForwardTask<'_>)| {
        let mut blocks = blocks.clone();
        let mut x = vec![[0.0; W]; s.state];
        for (i, y) in y.chunks_mut(s.len * s.dim).enumerate() {
            for block in &mut blocks {
                block.batch = task * per_task + i;
                vectorized(
                    #[inline(always)]
                    || forward_block::<N>(inputs, steps, block, &mut x, Some(&mut *y), None),
                );
                if let Some(last) = last.as_deref_mut() {
                    let last = &mut last[i * s.dim * s.state..];
                    for w in 0..block.valid {
                        for (n, x) in x.iter().enumerate() {
                            last[(block.d0 + w) * s.state + n] = x[w];
                        }
                    }
                }
            }
        }
    };
    let (rows, states) = (per_task * s.len * s.dim, per_task * s.dim * s.state);
    let lasts: Vec<Option<&mut [f32]>> = match last {
        Some(last) => last.chunks_mut(states).map(Some).collect(),
        None => (0..y.len().div_ceil(rows)).map(|_| None).collect(),
    };
    if parallel {
        let tasks = y.par_chunks_mut(rows).zip(lasts);
        tasks.enumerate().for_each(work);
    } else {
        let tasks = y.chunks_mut(rows).zip(lasts);
        tasks.enumerate().for_each(work);
    }
}

/// Buffers of one backward task.
struct Scratch {
    states: Vec<Lanes>,  // (L, N)
    decays: Vec<Lanes>,  // (L, N)
    ungated: Vec<Lanes>, // (L,)
    gx: Vec<Lanes>,      // (N,)
    zeros: Vec<Lanes>,   // (N,)
    to_b: Vec<Lanes>,    // (L, N): lanes of the gradient of B, summed once per group
    to_c: Vec<Lanes>,    // (L, N)
}

impl Scratch {
    fn new(s: ScanShape) -> Self {
        let steps = vec![[0.0; W]; s.len * s.state];
        Scratch {
            states: steps.clone(),
            decays: steps.clone(),
            ungated: vec![[0.0; W]; s.len],
            gx: vec![[0.0; W]; s.state],
            zeros: vec![[0.0; W]; s.state],
            to_b: steps.clone(),
            to_c: steps,
        }
    }
}

/// Per-channel gradient sums of one block: `A` `(N,)` lanes, the skip and the bias lanes.
struct ChannelGrads {
    a: Vec<Lanes>,
    d_skip: Lanes,
    bias: Lanes,
}

/// The gradients of one batch element's `u`, `delta`, `z` `(L, D)` (`z` empty when absent).
type RowGrads<'a> = (&'a mut [f32], &'a mut [f32], &'a mut [f32]);

/// Backward of one block: adds its share of the gradients of `B` and `C` to the lane sums
/// `scratch.to_b`, `scratch.to_c` and its per-channel sums to `channel`, writes its channels
/// of the gradients of `u`, `delta` and `z`. `gy` `(L, D)` and `g_last` `(D, N)` are the
/// gradients of `y` and of the last state for the block's batch element.
#[inline(always)]
fn backward_block<const N: usize>(
    inputs: &ScanInputs<'_>,
    steps: &Steps,
    block: &Block,
    (gy, g_last): (&[f32], Option<&[f32]>),
    scratch: &mut Scratch,
    channel: &mut ChannelGrads,
    (grad_u, grad_delta, grad_z): RowGrads<'_>,
) {
    let s = inputs.shape;
    let n = size::<N>(s.state);
    let trace = Trace {
        states: &mut scratch.states,
        decays: &mut scratch.decays,
        ungated: &mut scratch.ungated,
    };
    forward_block::<N>(inputs, steps, block, &mut scratch.gx, None, Some(trace));
    let (a, gx, grad_a) = (&block.a[..n], &mut scratch.gx[..n], &mut channel.a[..n]);
    for (k, gx) in gx.iter_mut().enumerate() {
        *gx = [0.0; W];
        if let Some(last) = g_last {
            for w in 0..block.valid {
                gx[w] = last[(block.d0 + w) * s.state + k];
            }
        }
    }
    for t in (0..s.len).rev() {
        let row = (block.batch * s.len + t) * s.dim + block.d0;
        let local = t * s.dim + block.d0; // the same row within the batch element
        let (dt, u, gate) = step_inputs(inputs, steps, block, row);
        let mut g_out = lanes(&gy[local..], block.valid); // d loss / d (y before the gate)
        if !steps.gate.is_empty() {
            let (ungated, slope) = (
                scratch.ungated[t],
                lanes(&steps.gate_slope[row..], block.valid),
            );
            let g_z: Lanes = std::array::from_fn(|w| g_out[w] * ungated[w] * slope[w]);
            store(&mut grad_z[local..], &g_z, block.valid);
            g_out = std::array::from_fn(|w| g_out[w] * gate[w]);
        }
        let bc = ((block.batch * s.len + t) * s.groups + block.group) * n;
        let (b, c) = (&inputs.b[bc..][..n], &inputs.c[bc..][..n]);
        let (to_b, to_c) = (
            &mut scratch.to_b[t * n..][..n],
            &mut scratch.to_c[t * n..][..n],
        );
        let x = &scratch.states[t * n..][..n];
        let x_prev = match t {
            0 => &scratch.zeros[..n],
            _ => &scratch.states[(t - 1) * n..][..n],
        };
        let decay = &scratch.decays[t * n..][..n];
        let (mut by_delta, mut by_u) = ([0.0; W], [0.0; W]);
        for k in 0..n {
            for w in 0..W {
                to_c[k][w] += g_out[w] * x[k][w];
                let g = gx[k][w] + g_out[w] * c[k]; // d loss / d x[t, k]
                let carried = decay[k][w] * x_prev[k][w];
                by_delta[w] += g * (a[k][w] * carried + u[w] * b[k]);
                by_u[w] += g * b[k];
                grad_a[k][w] += g * dt[w] * carried;
                to_b[k][w] += g * dt[w] * u[w];
                gx[k][w] = g * decay[k][w];
            }
        }
        let mut g_raw = by_delta; // d loss / d (delta + bias)
        if !steps.dt_slope.is_empty() {
            let slope = lanes(&steps.dt_slope[row..], block.valid);
            g_raw = std::array::from_fn(|w| by_delta[w] * slope[w]);
        }
        let g_u: Lanes = std::array::from_fn(|w| by_u[w] * dt[w] + g_out[w] * block.d_skip[w]);
        for w in 0..W {
            channel.d_skip[w] += g_out[w] * u[w];
            channel.bias[w] += g_raw[w];
        }
        store(&mut grad_delta[local..], &g_raw, block.valid);
        store(&mut grad_u[local..], &g_u, block.valid);
    }
}

/// Backward scan: the gradients of every input given `grad_y` `(B, L, D)` and optionally
/// the gradient of the last state `(B, D, N)`. Batch elements run in parallel when
/// `parallel`; their shares of the per-channel gradients (`A`, the skip, the bias) are
/// added in a fixed order, so results do not depend on the thread count.
pub fn scan_backward(
    inputs: &ScanInputs<'_>,
    grad_y: &[f32],
    grad_last: Option<&[f32]>,
    parallel: bool,
) -> Result<ScanGrads> {
    inputs.check()?;
    let s = inputs.shape;
    s.check(&[("grad_y", grad_y.len())])?;
    if let Some(last) = grad_last {
        s.check(&[("grad_last", last.len())])?;
    }
    let optional = |given: bool, name: &'static str| match given {
        true => filled_vec(name, s.expected_len(name), 0.0),
        false => Ok(Vec::new()),
    };
    let mut grads = ScanGrads {
        u: filled_vec("u", s.expected_len("u"), 0.0)?,
        delta: filled_vec("delta", s.expected_len("delta"), 0.0)?,
        a: filled_vec("A", s.expected_len("A"), 0.0)?,
        b: filled_vec("B", s.expected_len("B"), 0.0)?,
        c: filled_vec("C", s.expected_len("C"), 0.0)?,
        d_skip: optional(inputs.d_skip.is_some(), "D")?,
        z: filled_vec("z", s.expected_len("z"), 0.0)?, // emptied below when z is absent
        delta_bias: optional(inputs.delta_bias.is_some(), "delta_bias")?,
    };
    let steps = steps(inputs, true, parallel)?;
    let outer = (grad_y, grad_last);
    by_state_size!(
        s.state,
        backward_batches(inputs, &steps, outer, parallel, &mut grads)
    );
    if inputs.z.is_none() {
        grads.z = Vec::new();
    }
    Ok(grads)
}

/// `total += part` where both are given (the gradient of an absent input stays empty).
fn add_into(total: &mut [f32], part: &[f32]) {
    for (t, p) in total.iter_mut().zip(part) {
        *t += p;
    }
}

/// The gradients one task owns, for its batch elements: `u`, `delta`, `z` `(L, D)`, `B`, `C`
/// `(L, G, N)` each.
type TaskSlices<'a> = (
    &'a mut [f32],
    &'a mut [f32],
    &'a mut [f32],
    &'a mut [f32],
    &'a mut [f32],
);

/// Per-channel sums of one task: `A` `(D, N)`, the skip and the bias `(D,)`.
type ChannelSums = (Vec<f32>, Vec<f32>, Vec<f32>);

fn backward_batches<const N: usize>(
    inputs: &ScanInputs<'_>,
    steps: &Steps,
    (grad_y, grad_last): (&[f32], Option<&[f32]>),
    parallel: bool,
    grads: &mut ScanGrads,
) {
    let s = inputs.shape;
    let blocks = blocks(inputs);
    let per_task = batches_per_task(s);
    let (rows, bc_len, states) = (s.len * s.dim, s.len * s.groups * s.state, s.dim * s.state);
    let task = |(task, (gu, gd, gz, gb, gc)): (usize, TaskSlices<'_>)| -> ChannelSums {
        let mut blocks = blocks.clone();
        let mut scratch = Scratch::new(s);
        // each block's per-channel sums over the task's batch elements, kept as lanes
        let mut channels: Vec<ChannelGrads> = (0..blocks.len())
            .map(|_| ChannelGrads {
                a: vec![[0.0; W]; s.state],
                d_skip: [0.0; W],
                bias: [0.0; W],
            })
            .collect();
        let batches = gu.chunks_mut(rows).zip(gd.chunks_mut(rows));
        let batches = batches.zip(gb.chunks_mut(bc_len).zip(gc.chunks_mut(bc_len)));
        for (i, ((gu, gd), (gb, gc))) in batches.enumerate() {
            let batch = task * per_task + i;
            let gy = &grad_y[batch * rows..][..rows];
            let g_last = grad_last.map(|last| &last[batch * states..][..states]);
            let gz = &mut gz[i * rows..][..rows];
            for index in 0..blocks.len() {
                let block = &mut blocks[index];
                block.batch = batch;
                if block.d0.is_multiple_of(s.per_group()) {
                    scratch.to_b.fill([0.0; W]);
                    scratch.to_c.fill([0.0; W]);
                }
                let (block, channel) = (&blocks[index], &mut channels[index]);
                vectorized(
                    #[inline(always)]
                    || {
                        let row_grads = (&mut *gu, &mut *gd, &mut *gz);
                        let outer = (gy, g_last);
                        backward_block::<N>(
                            inputs,
                            steps,
                            block,
                            outer,
                            &mut scratch,
                            channel,
                            row_grads,
                        )
                    },
                );
                let group_done = blocks
                    .get(index + 1)
                    .is_none_or(|next| next.group != block.group);
                if group_done {
                    for t in 0..s.len {
                        for k in 0..s.state {
                            let at = (t * s.groups + block.group) * s.state + k;
                            gb[at] = lane_sum(scratch.to_b[t * s.state + k]);
                            gc[at] = lane_sum(scratch.to_c[t * s.state + k]);
                        }
                    }
                }
            }
        }
        let mut sums = (vec![0.0; states], vec![0.0; s.dim], vec![0.0; s.dim]);
        for (block, channel) in blocks.iter().zip(&channels) {
            for w in 0..block.valid {
                let d = block.d0 + w;
                for (n, g) in channel.a.iter().enumerate() {
                    sums.0[d * s.state + n] = g[w];
                }
                sums.1[d] = channel.d_skip[w];
                sums.2[d] = channel.bias[w];
            }
        }
        sums
    };
    let (rows, bc_len) = (per_task * rows, per_task * bc_len);
    let partials: Vec<ChannelSums> = if parallel {
        let tasks = grads
            .u
            .par_chunks_mut(rows)
            .zip(grads.delta.par_chunks_mut(rows));
        let tasks = tasks
            .zip(grads.b.par_chunks_mut(bc_len))
            .zip(grads.c.par_chunks_mut(bc_len));
        let tasks = tasks.zip(grads.z.par_chunks_mut(rows));
        let tasks = tasks.map(|((((gu, gd), gb), gc), gz)| (gu, gd, gz, gb, gc));
        tasks.enumerate().map(task).collect()
    } else {
        let tasks = grads.u.chunks_mut(rows).zip(grads.delta.chunks_mut(rows));
        let tasks = tasks
            .zip(grads.b.chunks_mut(bc_len))
            .zip(grads.c.chunks_mut(bc_len));
        let tasks = tasks.zip(grads.z.chunks_mut(rows));
        let tasks = tasks.map(|((((gu, gd), gb), gc), gz)| (gu, gd, gz, gb, gc));
        tasks.enumerate().map(task).collect()
    };
    for (a, d_skip, bias) in &partials {
        add_into(&mut grads.a, a);
        add_into(&mut grads.d_skip, d_skip);
        add_into(&mut grads.delta_bias, bias);
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Deterministic values in `[lo, hi)` (a small LCG: the tests need no RNG crate).
    fn values(seed: u64, len: usize, lo: f64, hi: f64) -> Vec<f64> {
        let mut state = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        (0..len)
            .map(|_| {
                state = state
                    .wrapping_mul(6_364_136_223_846_793_005)
                    .wrapping_add(1_442_695_040_888_963_407);
                lo + (hi - lo) * ((state >> 11) as f64 / (1u64 << 53) as f64)
            })
            .collect()
    }

    /// A scan's inputs in f64; the optional ones empty when absent.
    #[derive(Clone)]
    struct Case {
        shape: ScanShape,
        u: Vec<f64>,
        delta: Vec<f64>,
        a: Vec<f64>,
        b: Vec<f64>,
        c: Vec<f64>,
        d_skip: Vec<f64>,
        z: Vec<f64>,
        bias: Vec<f64>,
        softplus: bool,
    }

    /// The plain recurrence (`extras = false`) or the whole Mamba form: bias, softplus, skip
    /// and gate.
    fn case(shape: (usize, usize, usize, usize, usize), extras: bool) -> Case {
        let (batch, dim, len, state, groups) = shape;
        let shape = ScanShape {
            batch,
            dim,
            len,
            state,
            groups,
        };
        let n = |name| shape.expected_len(name).unwrap();
        let some = |v: Vec<f64>| if extras { v } else { Vec::new() };
        Case {
            shape,
            u: values(1, n("u"), -1.0, 1.0),
            delta: match extras {
                true => values(2, n("delta"), -3.0, 1.0),
                false => values(2, n("delta"), 0.01, 0.6),
            },
            a: values(3, n("A"), -2.0, -0.1),
            b: values(4, n("B"), -1.0, 1.0),
            c: values(5, n("C"), -1.0, 1.0),
            d_skip: some(values(6, n("D"), -1.0, 1.0)),
            z: some(values(7, n("z"), -3.0, 3.0)),
            bias: some(values(8, n("delta_bias"), -1.0, 1.0)),
            softplus: extras,
        }
    }

    fn f32s(x: &[f64]) -> Vec<f32> {
        x.iter().map(|&v| v as f32).collect()
    }

    /// The scan written out in f64, one step at a time: `(y, last_state)`.
    fn reference(k: &Case) -> (Vec<f64>, Vec<f64>) {
        let s = k.shape;
        let mut y = vec![0.0; s.batch * s.dim * s.len];
        let mut last = vec![0.0; s.batch * s.dim * s.state];
        for bi in 0..s.batch {
            for d in 0..s.dim {
                let g = d / (s.dim / s.groups);
                let mut x = vec![0.0; s.state];
                for t in 0..s.len {
                    let i = (bi * s.len + t) * s.dim + d;
                    let mut dt = k.delta[i] + k.bias.get(d).unwrap_or(&0.0);
                    if k.softplus {
                        dt = dt.exp().ln_1p();
                    }
                    for (n, x) in x.iter_mut().enumerate() {
                        let bc = ((bi * s.len + t) * s.groups + g) * s.state + n;
                        *x = (dt * k.a[d * s.state + n]).exp() * *x + dt * k.u[i] * k.b[bc];
                        y[i] += k.c[bc] * *x;
                    }
                    y[i] += k.d_skip.get(d).unwrap_or(&0.0) * k.u[i];
                    if let Some(z) = k.z.get(i) {
                        y[i] *= z / (1.0 + (-z).exp());
                    }
                }
                last[(bi * s.dim + d) * s.state..][..s.state].copy_from_slice(&x);
            }
        }
        (y, last)
    }

    fn given(v: &[f32]) -> Option<&[f32]> {
        (!v.is_empty()).then_some(v)
    }

    /// `f` of the case's inputs as f32 slices.
    fn with_inputs<R>(k: &Case, f: impl FnOnce(&ScanInputs<'_>) -> R) -> R {
        let (u, delta, a, b, c) = (
            f32s(&k.u),
            f32s(&k.delta),
            f32s(&k.a),
            f32s(&k.b),
            f32s(&k.c),
        );
        let (d_skip, z, bias) = (f32s(&k.d_skip), f32s(&k.z), f32s(&k.bias));
        let inputs = ScanInputs {
            d_skip: given(&d_skip),
            z: given(&z),
            delta_bias: given(&bias),
            softplus: k.softplus,
            ..ScanInputs::new(k.shape, &u, &delta, &a, &b, &c)
        };
        f(&inputs)
    }

    fn run(k: &Case, parallel: bool) -> (Vec<f32>, Vec<f32>) {
        with_inputs(k, |inputs| {
            let mut y = vec![0.0; k.shape.expected_len("y").unwrap()];
            let mut last = vec![0.0; k.shape.expected_len("last_state").unwrap()];
            scan_forward(inputs, parallel, &mut y, Some(&mut last)).unwrap();
            (y, last)
        })
    }

    fn grads(k: &Case, gy: &[f32], g_last: Option<&[f32]>, parallel: bool) -> ScanGrads {
        with_inputs(k, |inputs| {
            scan_backward(inputs, gy, g_last, parallel).unwrap()
        })
    }

    fn assert_close(found: &[f32], expected: &[f64], tolerance: f64, what: &str) {
        assert_eq!(found.len(), expected.len(), "{what}");
        for (i, (&f, &e)) in found.iter().zip(expected).enumerate() {
            assert!(
                (f as f64 - e).abs() <= tolerance * (1.0 + e.abs()),
                "{what}[{i}]: {f} vs {e}"
            );
        }
    }

    #[test]
    fn forward_equals_the_sequential_recurrence() {
        for extras in [false, true] {
            for (groups, dim) in [(1, 3), (2, 4), (4, 4), (1, 20), (2, 34)] {
                for state in [1, 3, 8, 13] {
                    let k = case((2, dim, 9, state, groups), extras);
                    let (y, last) = reference(&k);
                    let (found_y, found_last) = run(&k, false);
                    assert_close(&found_y, &y, 2e-5, "y");
                    assert_close(&found_last, &last, 2e-5, "last state");
                }
            }
        }
    }

    #[test]
    fn forward_without_the_last_state_gives_the_same_output() {
        // many short sequences (several batch elements per task) and a few long ones
        for shape in [(300, 20, 4, 8, 1), (3, 40, 17, 16, 2)] {
            let k = case(shape, true);
            for parallel in [false, true] {
                let (with_last, _) = run(&k, parallel);
                let mut y = vec![0.0; k.shape.expected_len("y").unwrap()];
                with_inputs(&k, |inputs| {
                    scan_forward(inputs, parallel, &mut y, None).unwrap()
                });
                assert_eq!(y, with_last);
            }
        }
    }

    #[test]
    fn parallel_and_every_instruction_set_give_the_same_bits() {
        let k = case((3, 40, 17, 16, 2), true);
        let serial = run(&k, false);
        assert_eq!(run(&k, true), serial);
        for (level, out) in crate::simd::tests::every_level(|| run(&k, false)) {
            assert_eq!(out, serial, "{level}");
        }
        let gy = f32s(&values(6, k.shape.expected_len("y").unwrap(), -1.0, 1.0));
        assert_eq!(grads(&k, &gy, None, true), grads(&k, &gy, None, false));
    }

    type Field = fn(&mut Case) -> &mut Vec<f64>;

    /// Every gradient entry against a central difference of the f64 reference, for the loss
    /// `sum(w * y) + sum(w_last * last_state)`.
    fn check_gradients(mut k: Case) {
        let w = values(17, k.shape.expected_len("y").unwrap(), -1.0, 1.0);
        let w_last = values(18, k.shape.expected_len("last_state").unwrap(), -1.0, 1.0);
        let loss = |k: &Case| {
            let (y, last) = reference(k);
            let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
            dot(&y, &w) + dot(&last, &w_last)
        };
        let g = grads(&k, &f32s(&w), Some(&f32s(&w_last)), false);
        let fields: [(&str, Field, &Vec<f32>); 8] = [
            ("u", |k| &mut k.u, &g.u),
            ("delta", |k| &mut k.delta, &g.delta),
            ("A", |k| &mut k.a, &g.a),
            ("B", |k| &mut k.b, &g.b),
            ("C", |k| &mut k.c, &g.c),
            ("D", |k| &mut k.d_skip, &g.d_skip),
            ("z", |k| &mut k.z, &g.z),
            ("delta_bias", |k| &mut k.bias, &g.delta_bias),
        ];
        for (name, field, found) in fields {
            let mut expected = Vec::new();
            for i in 0..field(&mut k).len() {
                let h = 1e-6;
                let x = field(&mut k)[i];
                field(&mut k)[i] = x + h;
                let up = loss(&k);
                field(&mut k)[i] = x - h;
                let down = loss(&k);
                field(&mut k)[i] = x;
                expected.push((up - down) / (2.0 * h));
            }
            assert_close(found, &expected, 3e-5, name);
        }
    }

    #[test]
    fn backward_equals_finite_differences_of_the_reference() {
        // 17 channels a group: a full block of lanes and one more
        check_gradients(case((2, 34, 5, 3, 2), false));
        check_gradients(case((2, 34, 5, 3, 2), true));
        check_gradients(case((3, 5, 4, 8, 1), true));
    }

    #[test]
    fn wrong_lengths_name_the_argument() {
        let k = case((1, 2, 3, 2, 1), false);
        let (u, a) = (f32s(&k.u), f32s(&k.a));
        let short = vec![0.0f32; 5];
        let inputs = ScanInputs::new(k.shape, &u, &u, &a, &short, &short);
        let mut y = vec![0.0; 6];
        let e = scan_forward(&inputs, false, &mut y, None).unwrap_err();
        assert_eq!(e.argument, "B");
        let inputs = ScanInputs {
            z: Some(&short),
            ..ScanInputs::new(k.shape, &u, &u, &a, &u, &u)
        };
        let e = scan_forward(&inputs, false, &mut y, None).unwrap_err();
        assert_eq!(e.argument, "z");
        let shape = ScanShape {
            groups: 3,
            ..k.shape
        };
        let e = shape.check(&[]).unwrap_err();
        assert!(e.message.contains("must divide"), "{e}");
        let inputs = ScanInputs::new(k.shape, &u, &u, &a, &u, &u);
        let e = scan_backward(&inputs, &short, None, false).unwrap_err();
        assert_eq!(e.argument, "grad_y");
        let e = ScanShape::of(&[1, 2], &[2, 2], &[1, 3, 1, 2]).unwrap_err();
        assert_eq!(e.argument, "u");
    }

    #[test]
    fn every_input_shape_is_checked() {
        // (B, L, D) = (2, 5, 3), N = 4, G = 1
        let (u, a, bc, d) = (&[2, 5, 3][..], &[3, 4][..], &[2, 5, 1, 4][..], &[3][..]);
        let shape = ScanShape::of_inputs([u, u, a, bc, bc], [Some(d), Some(u), None]).unwrap();
        assert_eq!((shape.batch, shape.len, shape.dim), (2, 5, 3));
        assert_eq!((shape.state, shape.groups), (4, 1));
        let e = ScanShape::of_inputs([u, u, &[2, 4], bc, bc], [None; 3]).unwrap_err();
        assert_eq!(
            e.to_string(),
            "A: expected (D, N) = [3, 4], got shape [2, 4]"
        );
        let e = ScanShape::of_inputs([u, &[2, 5], a, bc, bc], [None; 3]).unwrap_err();
        assert_eq!(e.argument, "delta");
        let e = ScanShape::of_inputs([u, u, a, bc, bc], [None, Some(&[1, 5, 3]), None]);
        assert_eq!(e.unwrap_err().argument, "z");
    }
}
