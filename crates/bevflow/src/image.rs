//! A small float image with the operations the tracker needs: blur, pyramid, gradients.

/// Row-major float image; `rows` along axis 0 (`v`), `cols` along axis 1 (`u`).
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub rows: usize,
    pub cols: usize,
    pub data: Vec<f32>,
}

impl Image {
    /// An image of the given height map.
    pub fn from_heights(heights: &[u8], rows: usize, cols: usize) -> Self {
        Self {
            rows,
            cols,
            data: heights.iter().map(|&h| f32::from(h)).collect(),
        }
    }

    /// Value at `(v, u)` (must be inside).
    #[inline]
    pub fn at(&self, v: usize, u: usize) -> f32 {
        self.data[v * self.cols + u]
    }

    /// Binomial [1 4 6 4 1] / 16 blur in both directions, border replicated.
    pub fn blur(&self) -> Self {
        self.blur_subsampled(1)
    }

    /// Blurred and halved (the blur sampled at every second pixel).
    pub fn downsample(&self) -> Self {
        self.blur_subsampled(2)
    }

    /// The binomial blur evaluated at every `step`-th row and column: the vertical pass at
    /// the kept rows only (whole rows, vectorised), then the horizontal one at the kept
    /// columns.
    fn blur_subsampled(&self, step: usize) -> Self {
        const K: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
        let (rows, cols) = (self.rows, self.cols);
        let (out_rows, out_cols) = (rows.div_ceil(step), cols.div_ceil(step));
        let clamp = |i: isize, n: usize| i.clamp(0, n as isize - 1) as usize;
        let mut data = Vec::with_capacity(out_rows * out_cols);
        // a kept row blurred vertically, padded by 2 replicated cells on each side
        let mut column = vec![0.0f32; cols + 4];
        for i in 0..out_rows {
            let v = (i * step) as isize;
            let source = |k: isize| &self.data[clamp(v + k - 2, rows) * cols..][..cols];
            let (r0, r1, r2, r3, r4) = (source(0), source(1), source(2), source(3), source(4));
            for (u, c) in column[2..cols + 2].iter_mut().enumerate() {
                *c = K[0] * (r0[u] + r4[u]) + K[1] * (r1[u] + r3[u]) + K[2] * r2[u];
            }
            let (first, last) = (column[2], column[cols + 1]);
            column[..2].fill(first);
            column[cols + 2..].fill(last);
            data.extend((0..out_cols).map(|j| {
                let c = &column[j * step..j * step + 5];
                K[0] * (c[0] + c[4]) + K[1] * (c[1] + c[3]) + K[2] * c[2]
            }));
        }
        Self {
            rows: out_rows,
            cols: out_cols,
            data,
        }
    }

    /// Central-difference gradients `(d/du, d/dv)`, one-sided at the border.
    pub fn gradients(&self) -> (Self, Self) {
        let (rows, cols) = (self.rows, self.cols);
        let mut gu = vec![0.0f32; rows * cols];
        let mut gv = vec![0.0f32; rows * cols];
        let d = &self.data;
        for v in 0..rows {
            let (up, down) = (v.saturating_sub(1), (v + 1).min(rows - 1));
            let dv = 1.0 / (down - up).max(1) as f32;
            let (row, above, below) = (v * cols, up * cols, down * cols);
            for u in 0..cols {
                gv[row + u] = (d[below + u] - d[above + u]) * dv;
            }
            if cols >= 2 {
                for u in 1..cols - 1 {
                    gu[row + u] = 0.5 * (d[row + u + 1] - d[row + u - 1]);
                }
                gu[row] = d[row + 1] - d[row];
                gu[row + cols - 1] = d[row + cols - 1] - d[row + cols - 2];
            }
        }
        (
            Self {
                rows,
                cols,
                data: gu,
            },
            Self {
                rows,
                cols,
                data: gv,
            },
        )
    }

    /// Bilinear sample at `(v, u)` inside the image (`0 <= v <= rows - 1`, same for `u`):
    /// no clamping, and truncation for the floor.
    #[inline(always)]
    pub fn sample_inside(&self, v: f32, u: f32) -> f32 {
        let (v0, u0) = (v as usize, u as usize);
        let (v1, u1) = ((v0 + 1).min(self.rows - 1), (u0 + 1).min(self.cols - 1));
        let (fv, fu) = (v - v0 as f32, u - u0 as f32);
        let (a, b) = (self.at(v0, u0), self.at(v0, u1));
        let (c, d) = (self.at(v1, u0), self.at(v1, u1));
        let top = a + fu * (b - a);
        let bottom = c + fu * (d - c);
        top + fv * (bottom - top)
    }

    /// Bilinear sample at `(v, u)`, border replicated.
    #[inline]
    pub fn sample(&self, v: f32, u: f32) -> f32 {
        // NaN clamps to NaN, then casts to 0
        let v = v.clamp(0.0, (self.rows - 1) as f32);
        let u = u.clamp(0.0, (self.cols - 1) as f32);
        self.sample_inside(v, u)
    }
}

/// `x` rounded down, without a libm call on baseline x86-64 (`|x| < 2^31`).
#[inline]
pub fn floor(x: f32) -> f32 {
    let t = x as i32 as f32;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

/// Gaussian pyramid, finest level first; stops before a side drops under `min_side`.
pub fn pyramid(base: Image, levels: usize, min_side: usize) -> Vec<Image> {
    let mut out = vec![base];
    while out.len() < levels {
        let Some(last) = out.last() else { break };
        if last.rows.div_ceil(2) < min_side || last.cols.div_ceil(2) < min_side {
            break;
        }
        let next = last.downsample();
        out.push(next);
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn blur_keeps_constants_and_mass_of_an_impulse() {
        let flat = Image {
            rows: 6,
            cols: 7,
            data: vec![3.0; 42],
        };
        assert!(flat.blur().data.iter().all(|&x| (x - 3.0).abs() < 1e-6));
        let mut data = vec![0.0; 81];
        data[40] = 1.0;
        let b = Image {
            rows: 9,
            cols: 9,
            data,
        }
        .blur();
        assert!((b.data.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert!((b.at(4, 4) - 36.0 / 256.0).abs() < 1e-6);
    }

    #[test]
    fn gradients_of_a_ramp() {
        let data = (0..20)
            .map(|i| (2 * (i % 5) + 3 * (i / 5)) as f32)
            .collect();
        let (gu, gv) = Image {
            rows: 4,
            cols: 5,
            data,
        }
        .gradients();
        assert!(gu.data.iter().all(|&x| (x - 2.0).abs() < 1e-6));
        assert!(gv.data.iter().all(|&x| (x - 3.0).abs() < 1e-6));
    }

    #[test]
    fn bilinear_sample_interpolates() {
        let img = Image {
            rows: 2,
            cols: 2,
            data: vec![0.0, 1.0, 2.0, 3.0],
        };
        assert!((img.sample(0.5, 0.5) - 1.5).abs() < 1e-6);
        assert!((img.sample(5.0, -1.0) - 2.0).abs() < 1e-6);
        assert!((img.sample_inside(1.0, 0.25) - 2.25).abs() < 1e-6);
        for x in [-2.5f32, -2.0, -0.1, 0.0, 0.7, 3.0, 1e6] {
            assert_eq!(floor(x), x.floor(), "{x}");
        }
    }

    #[test]
    fn pyramid_halves_until_min_side() {
        let img = Image {
            rows: 40,
            cols: 33,
            data: vec![0.0; 40 * 33],
        };
        let p = pyramid(img, 5, 8);
        let sides: Vec<_> = p.iter().map(|i| (i.rows, i.cols)).collect();
        assert_eq!(sides, vec![(40, 33), (20, 17), (10, 9)]);
    }
}
