//! Scratch (issue 19): is a robust statistic of the model fit's residual a
//! noise estimate? Fits the true depths, re-renders the frames from the
//! slices and prints the residual's RMS and its median-absolute-deviation
//! estimate, both relative to the frames' RMS, beside the true noise.
//! `noise_probe SCENE…` with SCENE `d3:NOISE` (96² diagonal3 σ = 4) or `t1:K`.
use lamina_solver::Medium;
use lamina_solver::experiments::{
    SimulatedCapture, simulate_textures, solve_capture, texture_pairs,
};
use lamina_solver::forward::{ForwardModel, Layer, Scene};
use lamina_solver::pattern::PhaseScheme;
use lamina_solver::pipeline::{DepthChoice, Method, SolveOptions};
use lamina_solver::simulate::Noise;

fn scene(spec: &str) -> (SimulatedCapture, f64) {
    let p: Vec<&str> = spec.split(':').collect();
    if p[0] == "d3" {
        let n: f64 = p[1].parse().unwrap();
        let noise = if n > 0.0 {
            Noise::Gaussian { relative_std: n }
        } else {
            Noise::None
        };
        let c = simulate_textures(
            &[(2, 5.0), (5, 15.0)],
            96,
            Medium::new(0.9, 4.0),
            PhaseScheme::Diagonal3,
            noise,
            1,
        )
        .unwrap();
        (c, n)
    } else {
        let k: usize = p[1].parse().unwrap();
        let (top, bottom) = texture_pairs(20, 2015)[k];
        let c = simulate_textures(
            &[(top, 5.0), (bottom, 15.0)],
            96,
            Medium::new(0.9, 24.0),
            PhaseScheme::Full18,
            Noise::None,
            2015 + k as u64,
        )
        .unwrap();
        (c, 0.0)
    }
}

fn main() {
    for spec in std::env::args().skip(1) {
        let (cap, noise) = scene(&spec);
        let opts = SolveOptions {
            depths: DepthChoice::Given(vec![5.0, 15.0]),
            method: Method::Model,
            ..SolveOptions::default()
        };
        let out = solve_capture(&cap, &opts).unwrap();
        let fitted = Scene {
            medium: cap.scene.medium,
            layers: out
                .slices
                .iter()
                .zip(&out.depths)
                .map(|(s, &t)| Layer {
                    depth_t: t,
                    radiance: s.clone(),
                })
                .collect(),
        };
        let model = ForwardModel::new(&fitted).unwrap();
        let (w, h) = (cap.frames[0].1.width, cap.frames[0].1.height);
        let band = 16;
        let (mut res, mut sq, mut peak) = (Vec::new(), 0.0f64, 0.0f32);
        for (pat, frame) in &cap.frames {
            let m = model.render(pat);
            for y in band..h - band {
                for x in band..w - band {
                    let o = frame.data[y * w + x];
                    peak = peak.max(o);
                    sq += (o as f64).powi(2);
                    res.push((o - m.data[y * w + x]) as f64);
                }
            }
        }
        let frame_rms = (sq / res.len() as f64).sqrt();
        let rms = (res.iter().map(|r| r * r).sum::<f64>() / res.len() as f64).sqrt();
        let mut abs: Vec<f64> = res.iter().map(|r| r.abs()).collect();
        abs.sort_by(f64::total_cmp);
        let mad = 1.4826 * abs[abs.len() / 2];
        println!(
            "{spec:8} true {:.4}  rms {:.4}  mad {:.4}  (relative to frame rms; residual {:?})",
            noise * peak as f64 / frame_rms,
            rms / frame_rms,
            mad / frame_rms,
            out.diagnostics["model_relative_residual"]
        );
    }
}
