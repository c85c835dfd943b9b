//! Quality Fusion's coarse fusion, per voxel (FSF-Net Eq. 8-10, and the voxel embedding the
//! U-Net reads), forward and backward in one pass each over the voxels. The tables come
//! from the network's parameters (built by torch, which carries their gradients on); this
//! computes, for a voxel of map `n`, column `p`, height `k`, with BEV label `b`, VQ label
//! `v` and VQ-Mamba's class probabilities `P`:
//!
//! - the gate features `f = [1, P[v], P[b], q_1 .. q_Q]` (`q` the column's trust maps);
//! - the gates `w_b = sigmoid(T[h, k, b, v, 0] . f + g0)` and `w_v` with `T[.., 1]`, `h`
//!   the map's future frame and `g0` the initial gate logit;
//! - `F_p^T` at the two labels, `fused = (alpha[n, b] (1 - w_b), alpha[n, v] w_v)`;
//! - the embedding `pair[b, v] + e[b] fused_b + e[v] fused_v` (`e` = `embed_fused`).
//!
//! Arrays are C order: `probs` `(N, P, Z, C)`, labels `(N, P, Z)`, `horizon` `(N,)`, `trust`
//! `(N, P, Q)`, `gate_table` `(F, Z, C, C, 2, G)` with `G = 3 + Q`, `alpha` `(N, C)`,
//! `pair` `(C, C, D)`, `embed` `(C, D)`; outputs `fused` `(N, P, Z, 2)`, `embedding`
//! `(N, P, Z, D)`, `gates` `(N, P, Z, 2)`.

use rayon::prelude::*;

use crate::error::{filled_vec, InputError, Result};
use crate::vmath;

/// Features of a gate besides the trust maps: the constant 1, `P[v]`, `P[b]`.
const FIXED_FEATURES: usize = 3;

/// The sizes of one call, every array checked against them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FusionShape {
    pub maps: usize,
    pub columns: usize,
    pub heights: usize,
    pub classes: usize,
    pub frames: usize,
    pub trust_maps: usize,
    pub embed: usize,
}

impl FusionShape {
    /// The sizes of arrays of these shapes, in the order of [`FusionInputs`]' fields.
    pub fn of_arrays(shapes: [&[usize]; 9]) -> Result<Self> {
        let [probs, bev, vq, horizon, trust, table, alpha, pair, embed] = shapes;
        let &[maps, columns, heights, classes] = probs else {
            return Err(shape_error("probs", "(N, P, Z, C)", probs));
        };
        let &[frames, ..] = table else {
            return Err(shape_error("gate_table", "(F, Z, C, C, 2, G)", table));
        };
        let trust_maps = match trust {
            &[_, _, q] => q,
            _ => return Err(shape_error("trust", "(N, P, Q)", trust)),
        };
        let embed_dim = match embed {
            &[_, d] => d,
            _ => return Err(shape_error("embed", "(C, D)", embed)),
        };
        let s = Self {
            maps,
            columns,
            heights,
            classes,
            frames,
            trust_maps,
            embed: embed_dim,
        };
        let (c, g) = (classes, s.gate_width());
        let expected: [(&'static str, &[usize], Vec<usize>, &str); 8] = [
            ("bev", bev, vec![maps, columns, heights], "(N, P, Z)"),
            ("vq", vq, vec![maps, columns, heights], "(N, P, Z)"),
            ("horizon", horizon, vec![maps], "(N,)"),
            ("trust", trust, vec![maps, columns, trust_maps], "(N, P, Q)"),
            (
                "gate_table",
                table,
                vec![frames, heights, c, c, 2, g],
                "(F, Z, C, C, 2, 3 + Q)",
            ),
            ("alpha", alpha, vec![maps, c], "(N, C)"),
            ("pair", pair, vec![c, c, embed_dim], "(C, C, D)"),
            ("embed", embed, vec![c, embed_dim], "(C, D)"),
        ];
        for (name, got, want, form) in expected {
            if got != want.as_slice() {
                return Err(InputError::new(
                    name,
                    format!("expected shape {form} = {want:?}, got {got:?}"),
                ));
            }
        }
        if classes == 0 {
            return Err(shape_error("probs", "(N, P, Z, C) with C >= 1", probs));
        }
        if embed_dim == 0 {
            return Err(shape_error("embed", "(C, D) with D >= 1", embed));
        }
        Ok(s)
    }

    /// `G`: the weights per gate of a table row.
    pub fn gate_width(&self) -> usize {
        FIXED_FEATURES + self.trust_maps
    }

    fn voxels_per_map(&self) -> usize {
        self.columns * self.heights
    }
}

fn shape_error(argument: &'static str, form: &str, got: &[usize]) -> InputError {
    InputError::new(argument, format!("expected shape {form}, got {got:?}"))
}

/// The arrays of a call (shapes as [`FusionShape`] says; see the module doc).
pub struct FusionInputs<'a> {
    pub shape: FusionShape,
    pub probs: &'a [f32],
    pub bev: &'a [i64],
    pub vq: &'a [i64],
    pub horizon: &'a [i64],
    pub trust: &'a [f32],
    pub gate_table: &'a [f32],
    pub alpha: &'a [f32],
    pub pair: &'a [f32],
    pub embed: &'a [f32],
    pub gate_init: f32,
}

/// What the forward writes.
pub struct FusionForward {
    pub fused: Vec<f32>,
    pub embedding: Vec<f32>,
    pub gates: Vec<f32>,
}

/// Gradients of the tables, shaped as the tables.
#[derive(Clone)]
pub struct FusionGrads {
    pub gate_table: Vec<f32>,
    pub alpha: Vec<f32>,
    pub pair: Vec<f32>,
    pub embed: Vec<f32>,
}

/// One voxel's labels and table positions, checked.
struct Voxel {
    b: usize,
    v: usize,
    row: usize,
}

impl FusionInputs<'_> {
    /// Fails unless every array has the length the shape gives it, every label is a class
    /// and every horizon a frame of the table.
    fn check(&self) -> Result<()> {
        let s = self.shape;
        let product = |dims: &[usize]| dims.iter().try_fold(1_usize, |a, &b| a.checked_mul(b));
        let (n, p, z, c) = (s.maps, s.columns, s.heights, s.classes);
        let lengths = [
            ("probs", self.probs.len(), product(&[n, p, z, c])),
            ("bev", self.bev.len(), product(&[n, p, z])),
            ("vq", self.vq.len(), product(&[n, p, z])),
            ("horizon", self.horizon.len(), Some(n)),
            ("trust", self.trust.len(), product(&[n, p, s.trust_maps])),
            (
                "gate_table",
                self.gate_table.len(),
                product(&[s.frames, z, c, c, 2, s.gate_width()]),
            ),
            ("alpha", self.alpha.len(), product(&[n, c])),
            ("pair", self.pair.len(), product(&[c, c, s.embed])),
            ("embed", self.embed.len(), product(&[c, s.embed])),
        ];
        for (name, got, want) in lengths {
            if Some(got) != want {
                return Err(InputError::new(
                    name,
                    format!("expected {want:?} values for the shape {s:?}, got {got}"),
                ));
            }
        }
        for (name, labels) in [("bev", self.bev), ("vq", self.vq)] {
            if let Some((i, l)) = labels.iter().enumerate().find(|(_, &l)| !in_range(l, c)) {
                return Err(InputError::new(
                    name,
                    format!("label {l} at voxel {i} is not a class of 0..{c}"),
                ));
            }
        }
        let f = s.frames;
        if let Some(h) = self.horizon.iter().find(|&&h| !in_range(h, f)) {
            return Err(InputError::new(
                "horizon",
                format!("frame {h} is not one of the gate table's 0..{f}"),
            ));
        }
        Ok(())
    }

    /// Voxel `i` (of map `n`, at height `k`): its labels and gate-table row.
    #[inline(always)]
    fn voxel(&self, n: usize, i: usize, k: usize) -> Voxel {
        let c = self.shape.classes;
        // checked by `check`: labels in 0..C, horizons in 0..F
        let b = self.bev[i] as usize;
        let v = self.vq[i] as usize;
        let h = self.horizon[n] as usize;
        let slot = h * self.shape.heights + k;
        let row = ((slot * c + b) * c + v) * 2 * self.shape.gate_width();
        Voxel { b, v, row }
    }

    /// The gate features of voxel `i` in column `p` of map `n`.
    #[inline(always)]
    fn features(&self, n: usize, p: usize, i: usize, x: &Voxel, out: &mut [f32]) {
        let c = self.shape.classes;
        let q = self.shape.trust_maps;
        out[0] = 1.0;
        out[1] = self.probs[i * c + x.v];
        out[2] = self.probs[i * c + x.b];
        let column = (n * self.shape.columns + p) * q;
        out[FIXED_FEATURES..].copy_from_slice(&self.trust[column..column + q]);
    }

    /// The two gates of voxel `x` with features `f`.
    #[inline(always)]
    fn gates(&self, x: &Voxel, f: &[f32]) -> (f32, f32) {
        let g = self.shape.gate_width();
        let weights = &self.gate_table[x.row..x.row + 2 * g];
        let dot = |w: &[f32]| w.iter().zip(f).map(|(a, b)| a * b).sum::<f32>();
        let at_bev = dot(&weights[..g]) + self.gate_init;
        let at_vq = dot(&weights[g..]) + self.gate_init;
        (vmath::sigmoid(at_bev), vmath::sigmoid(at_vq))
    }
}

fn in_range(value: i64, end: usize) -> bool {
    usize::try_from(value).is_ok_and(|v| v < end)
}

/// One map's share of the forward's outputs, with the map's index.
type MapOutputs<'a> = (usize, ((&'a mut [f32], &'a mut [f32]), &'a mut [f32]));

/// The forward of every voxel; `parallel` spreads the maps over the current rayon pool.
pub fn fusion_forward(inputs: &FusionInputs<'_>, parallel: bool) -> Result<FusionForward> {
    inputs.check()?; // the lengths: the products below fit
    let s = inputs.shape;
    let voxels = s.maps * s.voxels_per_map();
    let d = s.embed;
    let mut out = FusionForward {
        fused: filled_vec("probs", voxels.checked_mul(2), 0.0)?,
        embedding: filled_vec("probs", voxels.checked_mul(d), 0.0)?,
        gates: filled_vec("probs", voxels.checked_mul(2), 0.0)?,
    };
    let per_map = s.voxels_per_map();
    if per_map == 0 {
        return Ok(out); // no voxels: empty outputs
    }
    let map = |(n, ((fused, embedding), gates)): MapOutputs<'_>| {
        forward_map(inputs, n, fused, embedding, gates);
    };
    let tasks = out
        .fused
        .chunks_mut(2 * per_map)
        .zip(out.embedding.chunks_mut(d * per_map))
        .zip(out.gates.chunks_mut(2 * per_map));
    if parallel {
        tasks
            .enumerate()
            .collect::<Vec<_>>()
            .into_par_iter()
            .for_each(map);
    } else {
        tasks.enumerate().for_each(map);
    }
    Ok(out)
}

fn forward_map(
    inputs: &FusionInputs<'_>,
    n: usize,
    fused: &mut [f32],
    embedding: &mut [f32],
    gates: &mut [f32],
) {
    let s = inputs.shape;
    let (c, d) = (s.classes, s.embed);
    let mut f = vec![0.0_f32; s.gate_width()];
    for p in 0..s.columns {
        for k in 0..s.heights {
            let local = p * s.heights + k;
            let i = n * s.voxels_per_map() + local;
            let x = inputs.voxel(n, i, k);
            inputs.features(n, p, i, &x, &mut f);
            let (w_b, w_v) = inputs.gates(&x, &f);
            let fused_b = inputs.alpha[n * c + x.b] * (1.0 - w_b);
            let fused_v = inputs.alpha[n * c + x.v] * w_v;
            fused[2 * local] = fused_b;
            fused[2 * local + 1] = fused_v;
            gates[2 * local] = w_b;
            gates[2 * local + 1] = w_v;
            let pair = &inputs.pair[(x.b * c + x.v) * d..][..d];
            let (e_b, e_v) = (&inputs.embed[x.b * d..][..d], &inputs.embed[x.v * d..][..d]);
            let out = &mut embedding[local * d..][..d];
            for j in 0..d {
                out[j] = pair[j] + e_b[j] * fused_b + e_v[j] * fused_v;
            }
        }
    }
}

/// The gradients of the tables given those of `fused` and `embedding` (`gates` as the
/// forward wrote them); `parallel` spreads the maps over the current rayon pool, each
/// summing into tables of its own.
pub fn fusion_backward(
    inputs: &FusionInputs<'_>,
    gates: &[f32],
    grad_fused: &[f32],
    grad_embedding: &[f32],
    parallel: bool,
) -> Result<FusionGrads> {
    inputs.check()?; // the lengths: the products below fit
    let s = inputs.shape;
    let voxels = s.maps * s.voxels_per_map();
    for (name, got, per_voxel) in [
        ("gates", gates.len(), 2),
        ("grad_fused", grad_fused.len(), 2),
        ("grad_embedding", grad_embedding.len(), s.embed),
    ] {
        if Some(got) != voxels.checked_mul(per_voxel) {
            return Err(InputError::new(
                name,
                format!("expected {per_voxel} values per voxel of {voxels}, got {got}"),
            ));
        }
    }
    let zeros = || -> Result<FusionGrads> {
        Ok(FusionGrads {
            gate_table: filled_vec("gate_table", Some(inputs.gate_table.len()), 0.0)?,
            alpha: filled_vec("alpha", Some(inputs.alpha.len()), 0.0)?,
            pair: filled_vec("pair", Some(inputs.pair.len()), 0.0)?,
            embed: filled_vec("embed", Some(inputs.embed.len()), 0.0)?,
        })
    };
    let grads = [gates, grad_fused, grad_embedding];
    if !parallel {
        let mut acc = zeros()?;
        for n in 0..s.maps {
            backward_map(inputs, n, grads, &mut acc);
        }
        return Ok(acc);
    }
    let partial = (0..s.maps)
        .into_par_iter()
        .map(|n| {
            let mut acc = zeros()?;
            backward_map(inputs, n, grads, &mut acc);
            Ok(acc)
        })
        .collect::<Result<Vec<FusionGrads>>>()?;
    let mut total = zeros()?;
    for part in &partial {
        for (sum, add) in [
            (&mut total.gate_table, &part.gate_table),
            (&mut total.alpha, &part.alpha),
            (&mut total.pair, &part.pair),
            (&mut total.embed, &part.embed),
        ] {
            sum.iter_mut().zip(add).for_each(|(a, b)| *a += b);
        }
    }
    Ok(total)
}

fn backward_map(
    inputs: &FusionInputs<'_>,
    n: usize,
    [gates, g_fused, g_embed]: [&[f32]; 3],
    acc: &mut FusionGrads,
) {
    let s = inputs.shape;
    let (c, d, g) = (s.classes, s.embed, s.gate_width());
    let mut f = vec![0.0_f32; g];
    for p in 0..s.columns {
        for k in 0..s.heights {
            let i = n * s.voxels_per_map() + p * s.heights + k;
            let x = inputs.voxel(n, i, k);
            inputs.features(n, p, i, &x, &mut f);
            let (w_b, w_v) = (gates[2 * i], gates[2 * i + 1]);
            let (a_b, a_v) = (inputs.alpha[n * c + x.b], inputs.alpha[n * c + x.v]);
            let (fused_b, fused_v) = (a_b * (1.0 - w_b), a_v * w_v);
            let ge = &g_embed[i * d..][..d];
            let (e_b, e_v) = (&inputs.embed[x.b * d..][..d], &inputs.embed[x.v * d..][..d]);
            let dot = |e: &[f32]| e.iter().zip(ge).map(|(a, b)| a * b).sum::<f32>();
            let g_fused_b = g_fused[2 * i] + dot(e_b);
            let g_fused_v = g_fused[2 * i + 1] + dot(e_v);
            let pair = &mut acc.pair[(x.b * c + x.v) * d..][..d];
            pair.iter_mut().zip(ge).for_each(|(a, b)| *a += b);
            let embed_b = &mut acc.embed[x.b * d..][..d];
            embed_b
                .iter_mut()
                .zip(ge)
                .for_each(|(a, b)| *a += b * fused_b);
            let embed_v = &mut acc.embed[x.v * d..][..d];
            embed_v
                .iter_mut()
                .zip(ge)
                .for_each(|(a, b)| *a += b * fused_v);
            acc.alpha[n * c + x.b] += g_fused_b * (1.0 - w_b);
            acc.alpha[n * c + x.v] += g_fused_v * w_v;
            // through the sigmoids: d fused_b / d logit = -a_b w_b (1 - w_b), and + for v
            let logit_b = -g_fused_b * a_b * w_b * (1.0 - w_b);
            let logit_v = g_fused_v * a_v * w_v * (1.0 - w_v);
            let rows = &mut acc.gate_table[x.row..x.row + 2 * g];
            let (row_b, row_v) = rows.split_at_mut(g);
            for ((rb, rv), &fj) in row_b.iter_mut().zip(row_v).zip(&f) {
                *rb += logit_b * fj;
                *rv += logit_v * fj;
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Owned arrays of a small call: 2 maps of 3 columns x 2 heights, 4 classes, 2 frames,
    /// 1 trust map, embedding width 3; values from a fixed sequence.
    struct Case {
        shape: FusionShape,
        probs: Vec<f32>,
        bev: Vec<i64>,
        vq: Vec<i64>,
        horizon: Vec<i64>,
        trust: Vec<f32>,
        table: Vec<f32>,
        alpha: Vec<f32>,
        pair: Vec<f32>,
        embed: Vec<f32>,
    }

    fn values(len: usize, seed: usize, scale: f32) -> Vec<f32> {
        (0..len)
            .map(|i| (((i + seed) * 7919 % 997) as f32 / 498.5 - 1.0) * scale)
            .collect()
    }

    fn small_case() -> Case {
        let shape = FusionShape {
            maps: 2,
            columns: 3,
            heights: 2,
            classes: 4,
            frames: 2,
            trust_maps: 1,
            embed: 3,
        };
        let voxels = 12;
        let (c, g) = (4, shape.gate_width());
        Case {
            shape,
            probs: values(voxels * c, 1, 1.0).iter().map(|v| v.abs()).collect(),
            bev: (0..voxels).map(|i| (i * 3 % c) as i64).collect(),
            vq: (0..voxels).map(|i| (i * 5 % c) as i64).collect(),
            horizon: vec![1, 0],
            trust: values(6, 2, 1.0).iter().map(|v| v.abs()).collect(),
            table: values(2 * 2 * c * c * 2 * g, 3, 2.0),
            alpha: values(2 * c, 4, 1.0)
                .iter()
                .map(|v| v.abs() + 0.5)
                .collect(),
            pair: values(c * c * 3, 5, 1.0),
            embed: values(c * 3, 6, 1.0),
        }
    }

    impl Case {
        fn inputs(&self) -> FusionInputs<'_> {
            FusionInputs {
                shape: self.shape,
                probs: &self.probs,
                bev: &self.bev,
                vq: &self.vq,
                horizon: &self.horizon,
                trust: &self.trust,
                gate_table: &self.table,
                alpha: &self.alpha,
                pair: &self.pair,
                embed: &self.embed,
                gate_init: -2.0,
            }
        }
    }

    #[test]
    fn one_voxel_by_hand() {
        let case = small_case();
        let out = fusion_forward(&case.inputs(), false).unwrap();
        // map 1 (frame 0), column 2, height 1: voxel 11
        let (i, n, p, k) = (11, 1, 2, 1);
        let (b, v) = (case.bev[i] as usize, case.vq[i] as usize);
        let f = [
            1.0,
            case.probs[i * 4 + v],
            case.probs[i * 4 + b],
            case.trust[n * 3 + p],
        ];
        let row = (((k * 4) + b) * 4 + v) * 8; // frame 0, height k
        let gate = |w: &[f32]| {
            let z: f32 = w.iter().zip(&f).map(|(a, b)| a * b).sum();
            1.0 / (1.0 + (-(z - 2.0)).exp())
        };
        let (w_b, w_v) = (
            gate(&case.table[row..row + 4]),
            gate(&case.table[row + 4..row + 8]),
        );
        let fused_b = case.alpha[n * 4 + b] * (1.0 - w_b);
        let fused_v = case.alpha[n * 4 + v] * w_v;
        assert!((out.fused[2 * i] - fused_b).abs() < 1e-6);
        assert!((out.fused[2 * i + 1] - fused_v).abs() < 1e-6);
        assert!((out.gates[2 * i] - w_b).abs() < 1e-6);
        for j in 0..3 {
            let want = case.pair[(b * 4 + v) * 3 + j]
                + case.embed[b * 3 + j] * fused_b
                + case.embed[v * 3 + j] * fused_v;
            assert!((out.embedding[i * 3 + j] - want).abs() < 1e-6);
        }
    }

    /// `sum(fused * r) + sum(embedding * s)` for fixed `r`, `s`: a scalar to differentiate.
    fn objective(case: &Case) -> f64 {
        let out = fusion_forward(&case.inputs(), false).unwrap();
        let r = values(out.fused.len(), 7, 1.0);
        let s = values(out.embedding.len(), 8, 1.0);
        let dot =
            |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| f64::from(x * y)).sum::<f64>();
        dot(&out.fused, &r) + dot(&out.embedding, &s)
    }

    #[test]
    fn gradients_match_finite_differences() {
        let case = small_case();
        let out = fusion_forward(&case.inputs(), false).unwrap();
        let r = values(out.fused.len(), 7, 1.0);
        let s = values(out.embedding.len(), 8, 1.0);
        let serial = fusion_backward(&case.inputs(), &out.gates, &r, &s, false).unwrap();
        let parallel = fusion_backward(&case.inputs(), &out.gates, &r, &s, true).unwrap();
        let eps = 1e-2_f32;
        let check = |grads: &FusionGrads| {
            for which in 0..4 {
                let len = [
                    case.table.len(),
                    case.alpha.len(),
                    case.pair.len(),
                    case.embed.len(),
                ][which];
                for index in 0..len {
                    let moved = |delta: f32| {
                        let mut c = small_case();
                        let table = match which {
                            0 => &mut c.table,
                            1 => &mut c.alpha,
                            2 => &mut c.pair,
                            _ => &mut c.embed,
                        };
                        table[index] += delta;
                        objective(&c)
                    };
                    let numeric = (moved(eps) - moved(-eps)) / f64::from(2.0 * eps);
                    let got =
                        [&grads.gate_table, &grads.alpha, &grads.pair, &grads.embed][which][index];
                    assert!(
                        (f64::from(got) - numeric).abs() < 2e-3 * numeric.abs().max(1.0),
                        "table {which} entry {index}: {got} against {numeric}"
                    );
                }
            }
        };
        check(&serial);
        check(&parallel);
        assert!(serial.gate_table.iter().any(|&g| g != 0.0));
    }

    #[test]
    fn bad_shapes_labels_and_frames_are_refused() {
        let case = small_case();
        let shapes: [&[usize]; 9] = [
            &[2, 3, 2, 4],
            &[2, 3, 2],
            &[2, 3, 2],
            &[2],
            &[2, 3, 1],
            &[2, 2, 4, 4, 2, 4],
            &[2, 4],
            &[4, 4, 3],
            &[4, 3],
        ];
        assert_eq!(FusionShape::of_arrays(shapes).unwrap(), case.shape);
        let mut wrong = shapes;
        wrong[5] = &[2, 2, 4, 4, 2, 3];
        let err = FusionShape::of_arrays(wrong).err().unwrap();
        assert!(
            err.to_string()
                .starts_with("gate_table: expected shape (F, Z, C, C, 2, 3 + Q)"),
            "{err}"
        );
        let mut wrong = shapes;
        wrong[0] = &[2, 3, 8];
        assert!(FusionShape::of_arrays(wrong)
            .err()
            .unwrap()
            .to_string()
            .starts_with("probs:"));
        let mut bad = small_case();
        bad.vq[5] = 4;
        let err = fusion_forward(&bad.inputs(), false).err().unwrap();
        assert_eq!(
            err.to_string(),
            "vq: label 4 at voxel 5 is not a class of 0..4"
        );
        let mut bad = small_case();
        bad.horizon[0] = 2;
        let err = fusion_forward(&bad.inputs(), false).err().unwrap();
        assert_eq!(
            err.to_string(),
            "horizon: frame 2 is not one of the gate table's 0..2"
        );
        let mut short = small_case();
        short.alpha.pop();
        let err = fusion_forward(&short.inputs(), false).err().unwrap();
        assert!(
            err.to_string()
                .starts_with("alpha: expected Some(8) values"),
            "{err}"
        );
        let mut empty = small_case();
        empty.shape.columns = 0;
        (empty.probs, empty.bev, empty.vq, empty.trust) = (vec![], vec![], vec![], vec![]);
        let out = fusion_forward(&empty.inputs(), true).unwrap();
        assert!(out.fused.is_empty() && out.embedding.is_empty());
        let grads = fusion_backward(&empty.inputs(), &[], &[], &[], true).unwrap();
        assert!(grads.gate_table.iter().all(|&g| g == 0.0));
        let out = fusion_forward(&case.inputs(), false).unwrap();
        let err = fusion_backward(
            &case.inputs(),
            &out.gates,
            &out.gates[1..],
            &out.embedding,
            false,
        );
        assert!(err
            .err()
            .unwrap()
            .to_string()
            .starts_with("grad_fused: expected 2 values per voxel"));
    }
}
