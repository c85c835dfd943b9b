//! Stage timings of the engine on a raw `(T, 200, 200, 16)` uint8 file:
//! `cargo run --release --example timing -- FILE T`.

use std::time::Instant;

use bevflow::estimate::{estimate_homography, EstimateParams};
use bevflow::forecast::{forecast, ForecastParams, HistoryShape};
use bevflow::heightmap::height_map_unchecked;
use bevflow::matching::correspondences;
use bevflow::{warp, Edge, Grid, Homography};

fn time<T>(name: &str, reps: usize, mut f: impl FnMut() -> T) -> T {
    let reps = std::env::var("REPS")
        .ok()
        .and_then(|r| r.parse().ok())
        .unwrap_or(reps);
    let mut out = f();
    let start = Instant::now();
    for _ in 0..reps {
        out = f();
    }
    println!(
        "{name:>16}: {:8.3} ms",
        start.elapsed().as_secs_f64() * 1e3 / reps as f64
    );
    out
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().collect();
    let path = args.get(1).ok_or("usage: timing FILE T")?;
    let frames: usize = args.get(2).ok_or("usage: timing FILE T")?.parse()?;
    let data = std::fs::read(path)?;
    let grid = Grid::new("vol", 200, 200, 16)?;
    let v = grid.voxels();
    let (a, b) = (
        &data[(frames - 2) * v..(frames - 1) * v],
        &data[(frames - 1) * v..frames * v],
    );
    let h0 = time("height map", 50, || height_map_unchecked(a, grid));
    let h1 = height_map_unchecked(b, grid);
    let params = EstimateParams::default();
    let img = bevflow::image::Image::from_heights(&h0, 200, 200);
    let blurred = time("blur", 50, || img.blur());
    time("pyramid", 50, || {
        bevflow::image::pyramid(blurred.clone(), 4, 12)
    });
    let gradients = time("gradients", 50, || blurred.gradients());
    time("min eigenvalues", 50, || {
        bevflow::features::min_eigenvalues(&blurred, &gradients)
    });
    let c = time("corners", 50, || {
        bevflow::features::corners(&blurred, &gradients, &params.track.corners)
    });
    println!("{} corners", c.len());
    let m = time("correspondences", 20, || {
        correspondences(&h0, &h1, 200, 200, &params.track)
    });
    println!("{} correspondences", m.len());
    let (h, ratio) = time("estimate", 20, || {
        estimate_homography(&h0, &h1, 200, 200, &params)
    })?;
    println!("ratio {ratio:.3}\n{h}");
    time("warp", 50, || {
        warp(b, grid, &Homography::identity(), Edge::Free)
    })?;
    let p = ForecastParams::default();
    time("forecast", 20, || {
        forecast(
            &data[..frames * v],
            HistoryShape::single(frames, grid),
            &p,
            None,
        )
    })?;
    Ok(())
}
