//! The paper's supplementary analyses of a trained run (its linear-probe and opacity-correlation
//! tables): how linearly the simulator state can be read from three stages of the model, and
//! whether the learned opacity α behaves like a depth confidence.
//!
//! - Representations of each probed frame, as the trained policy computes them:
//!   the flat 2D patch features (the semantic stream the GST reads, mean-pooled over each
//!   image's P patches), the pooled visual tokens (the GST's N_g tokens, or a flat variant's
//!   patch tokens, mean-pooled per image), and the DA-CoT tokens R_τ at τ = 1 (the first Euler
//!   step; all N_r tokens, concatenated). Per-image pools are concatenated over the T_o·M images.
//! - Targets: numeric features of the dataset (`label=FEATURE[a:b]`), or the distance between
//!   two 3-vectors (`label=|FEATURE[a:b]-FEATURE[c:d]|`).
//! - Probes: ridge regression on standardised features, fitted on the frames of 80% of the
//!   episodes (a seeded split), its penalty chosen on a quarter of those episodes held out,
//!   scored by R² (1 − SS_res/SS_tot, averaged over the target's dimensions) on the other 20%.
//! - Opacity: Pearson ρ(α, −u∇) over every patch of every probed frame, u∇ the depth-gradient
//!   magnitude of the patch-depth grid (central differences) averaged over each patch's 3×3
//!   neighbourhood — the first depth-uncertainty proxy of the paper; also ρ(α, −d).

use std::path::Path;

use candle_core::{Device, Tensor};
use gaussvla_data::loader::build_batch;
use gaussvla_data::source::{frames_of, split_episodes, DataSpec, SampleSource};
use gaussvla_model::checkpoint::Checkpoint;
use gaussvla_model::GaussVla;
use serde::Serialize;

use crate::config::TrainConfig;
use crate::run::{open_source, to_train_batch, RunError, RunOptions, RunResult, CONFIG_COPY};
use crate::trainer::load_encoder;

/// Ridge penalties tried, per training frame (λ = factor · n).
const RIDGE_FACTORS: [f64; 7] = [1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0, 100.0];
/// Frames per forward pass.
const BATCH: usize = 32;

/// One slice `FEATURE[a:b]` of a numeric feature.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FeatureSlice {
    pub feature: String,
    pub from: usize,
    pub to: usize,
}

/// What a probe predicts.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub enum TargetExpr {
    Slice(FeatureSlice),
    /// The Euclidean distance between two slices of equal width.
    Distance(FeatureSlice, FeatureSlice),
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ProbeTarget {
    pub label: String,
    pub expr: TargetExpr,
}

fn parse_slice(text: &str) -> Result<FeatureSlice, String> {
    let text = text.trim();
    let (feature, range) = text
        .strip_suffix(']')
        .and_then(|t| t.split_once('['))
        .ok_or_else(|| format!("`{text}`: expected FEATURE[a:b]"))?;
    let (a, b) = range.split_once(':').ok_or_else(|| format!("`{text}`: expected a range a:b"))?;
    let parse = |v: &str| v.trim().parse::<usize>().map_err(|_| format!("`{text}`: `{v}` is not an index"));
    let (from, to) = (parse(a)?, parse(b)?);
    if from >= to || feature.is_empty() {
        return Err(format!("`{text}`: expected a feature and a non-empty range a:b with a < b"));
    }
    Ok(FeatureSlice { feature: feature.trim().to_string(), from, to })
}

impl ProbeTarget {
    /// `label=FEATURE[a:b]` or `label=|FEATURE[a:b]-FEATURE[c:d]|`.
    pub fn parse(text: &str) -> Result<Self, String> {
        let (label, expr) = text
            .split_once('=')
            .ok_or_else(|| format!("probe target `{text}`: expected label=expression"))?;
        let expr = expr.trim();
        let expr = match expr.strip_prefix('|').and_then(|e| e.strip_suffix('|')) {
            Some(inner) => {
                let (a, b) = inner
                    .split_once("]-")
                    .ok_or_else(|| format!("probe target `{text}`: expected |FEATURE[a:b]-FEATURE[c:d]|"))?;
                let (a, b) = (parse_slice(&format!("{a}]"))?, parse_slice(b)?);
                if a.to - a.from != b.to - b.from {
                    return Err(format!("probe target `{text}`: the two slices differ in width"));
                }
                TargetExpr::Distance(a, b)
            }
            None => TargetExpr::Slice(parse_slice(expr)?),
        };
        Ok(Self { label: label.trim().to_string(), expr })
    }

    /// The Meta-World targets of python/generate_metaworld.py's datasets.
    pub fn metaworld() -> Vec<Self> {
        [
            "end-effector position=observation.state[0:3]",
            "object centre (3D position)=observation.environment_state[0:3]",
            "gripper-object distance=|observation.state[0:3]-observation.environment_state[0:3]|",
            "goal position=observation.environment_state[6:9]",
        ]
        .iter()
        .map(|t| Self::parse(t).expect("a valid target"))
        .collect()
    }
}

#[derive(Debug, Clone)]
pub struct ProbeOptions {
    /// The dataset to probe on (default: the run's).
    pub dataset: Option<std::path::PathBuf>,
    /// Frames probed at most (every k-th frame of every episode).
    pub frames: usize,
    pub seed: u64,
    pub targets: Vec<ProbeTarget>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Representation {
    pub name: String,
    pub width: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct ProbeScore {
    pub target: String,
    pub representation: String,
    /// Held-out R² (mean over the target's dimensions).
    pub r2: f64,
    /// The ridge penalty chosen, per training frame.
    pub ridge: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Correlation {
    pub proxy: String,
    pub pearson: f64,
    /// 95% interval by Fisher's z over `patches` (patches of one image are not independent:
    /// read it as a lower bound on the uncertainty).
    pub ci95: (f64, f64),
    pub patches: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct ProbeReport {
    pub checkpoint: String,
    pub dataset: String,
    pub frames_fit: usize,
    pub frames_test: usize,
    pub episodes_fit: usize,
    pub episodes_test: usize,
    pub representations: Vec<Representation>,
    pub scores: Vec<ProbeScore>,
    pub opacity: Vec<Correlation>,
}

/// Rows of one representation, frame by frame.
#[derive(Default)]
struct Rows {
    width: usize,
    values: Vec<f64>,
}

impl Rows {
    fn push_tensor(&mut self, t: &Tensor) -> RunResult<()> {
        let flat = t.flatten_from(1)?.to_dtype(candle_core::DType::F64)?;
        self.width = flat.dim(1)?;
        self.values.extend(flat.flatten_all()?.to_vec1::<f64>()?);
        Ok(())
    }
    fn row(&self, i: usize) -> &[f64] {
        &self.values[i * self.width..(i + 1) * self.width]
    }
}

/// Mean over the tokens of each image: (B, n_images·n, d) → (B, n_images, d).
fn pool_per_image(tokens: &Tensor, n_images: usize) -> RunResult<Tensor> {
    let (b, n, d) = tokens.dims3()?;
    Ok(tokens.reshape((b, n_images, n / n_images, d))?.mean(2)?)
}

/// Runs the probes and the opacity correlation on a checkpoint directory.
pub fn probe(checkpoint_dir: &Path, opts: &ProbeOptions) -> RunResult<ProbeReport> {
    let device = Device::Cpu;
    let ckpt = Checkpoint::load(checkpoint_dir, &device)?;
    let cfg = ckpt.config.clone();
    let model = ckpt.policy(&device)?;
    let train_path = checkpoint_dir.join(CONFIG_COPY);
    let mut train =
        TrainConfig::load(&train_path).map_err(|e| RunError(format!("{}: {}", e.file, e.message)))?;
    if let Some(root) = &opts.dataset {
        train.data.root = root.clone();
    }
    train.data = DataSpec { val_fraction: 0.0, ..train.data };
    let source = open_source(&train, &cfg, &RunOptions { quiet: true, ..Default::default() })?;
    let encoder = load_encoder(checkpoint_dir, &cfg, &device)?;

    // Targets, checked against the dataset before anything runs.
    let mut target_columns = Vec::new();
    for t in &opts.targets {
        target_columns.push(target_values(&source, t)?);
    }
    let (fit_eps, test_eps) = split_episodes(source.episodes(), 0.2, opts.seed);
    let (all_fit, all_test) = (frames_of(&fit_eps), frames_of(&test_eps));
    let total = all_fit.len() + all_test.len();
    let stride = total.div_ceil(opts.frames.max(1)).max(1);
    let fit: Vec<usize> = all_fit.iter().copied().step_by(stride).collect();
    let test: Vec<usize> = all_test.iter().copied().step_by(stride).collect();
    if fit.len() < 4 || test.len() < 2 {
        return Err(RunError(format!(
            "{}: too few frames to probe ({} to fit, {} to test); use a larger dataset",
            train.data.root.display(),
            fit.len(),
            test.len()
        )));
    }
    let frames: Vec<usize> = fit.iter().chain(&test).copied().collect();

    let mut names = vec!["flat 2D patch features".to_string()];
    names.push(if cfg.has_gst() { "pooled GST tokens" } else { "pooled flat 2D tokens" }.to_string());
    if cfg.dacot.is_on() {
        names.push("DA-CoT tokens R_τ".to_string());
    }
    let mut rows: Vec<Rows> = names.iter().map(|_| Rows::default()).collect();
    let mut alpha = Vec::new();
    let mut u_grad = Vec::new();
    let mut depth_values = Vec::new();
    for chunk in frames.chunks(BATCH) {
        let batch = build_batch(&source, 0, chunk)?;
        let train_batch = to_train_batch(&batch, &source.shape, source.semantic, &device)?;
        let inputs = train_batch.policy_inputs(encoder.as_ref())?;
        let obs = model.observe(&inputs)?;
        let images = cfg.num_images();
        let b = chunk.len();
        let semantic = inputs.semantic.reshape((b, images * cfg.num_patches(), cfg.d_sem))?;
        rows[0].push_tensor(&pool_per_image(&semantic, images)?)?;
        rows[1].push_tensor(&pool_per_image(&obs.visual_tokens, images)?)?;
        if cfg.dacot.is_on() {
            rows[2].push_tensor(&dacot_tokens(&model, &obs, b, &device)?)?;
        }
        if let Some(gst) = &obs.gst {
            let grid = cfg.patch_grid();
            let a = gst.alpha.flatten_all()?.to_dtype(candle_core::DType::F64)?.to_vec1::<f64>()?;
            let d = inputs.depth.flatten_all()?.to_dtype(candle_core::DType::F64)?.to_vec1::<f64>()?;
            for (image_alpha, image_depth) in a.chunks(grid * grid).zip(d.chunks(grid * grid)) {
                alpha.extend_from_slice(image_alpha);
                u_grad.extend(depth_gradient_proxy(image_depth, grid));
                depth_values.extend_from_slice(image_depth);
            }
        }
    }

    let mut scores = Vec::new();
    let (fit_n, test_n) = (fit.len(), test.len());
    // Penalty selection on the last quarter of the fitting episodes.
    let (inner_fit_eps, inner_val_eps) = split_episodes(&fit_eps, 0.25, opts.seed.wrapping_add(1));
    let in_eps =
        |eps: &[gaussvla_data::chunks::Episode], f: usize| eps.iter().any(|e| (e.from..e.to).contains(&f));
    let inner_fit: Vec<usize> = (0..fit_n).filter(|&i| in_eps(&inner_fit_eps, fit[i])).collect();
    let inner_val: Vec<usize> = (0..fit_n).filter(|&i| in_eps(&inner_val_eps, fit[i])).collect();
    for (t, columns) in opts.targets.iter().zip(&target_columns) {
        let y_of =
            |frame: usize| -> &[f64] { &columns.values[frame * columns.width..(frame + 1) * columns.width] };
        for (name, r) in names.iter().zip(&rows) {
            let x_of = |i: usize| r.row(i);
            let best = RIDGE_FACTORS
                .iter()
                .map(|&factor| {
                    let model = Ridge::fit(&inner_fit, &x_of, &|i| y_of(fit[i]), factor)?;
                    Ok((model.r2(&inner_val, &x_of, &|i| y_of(fit[i])), factor))
                })
                .collect::<RunResult<Vec<_>>>()?
                .into_iter()
                .filter(|(r2, _)| r2.is_finite())
                .max_by(|a, b| a.0.total_cmp(&b.0))
                .map_or(1.0, |(_, f)| f);
            let all_fit_rows: Vec<usize> = (0..fit_n).collect();
            let ridge = Ridge::fit(&all_fit_rows, &x_of, &|i| y_of(fit[i]), best)?;
            let test_rows: Vec<usize> = (fit_n..fit_n + test_n).collect();
            let r2 = ridge.r2(&test_rows, &x_of, &|i| y_of(test[i - fit_n]));
            scores.push(ProbeScore {
                target: t.label.clone(),
                representation: name.clone(),
                r2,
                ridge: best,
            });
        }
    }
    let mut opacity = Vec::new();
    if !alpha.is_empty() {
        let neg = |v: &[f64]| v.iter().map(|x| -x).collect::<Vec<_>>();
        for (proxy, u) in [
            ("u∇: depth-gradient magnitude (3×3 patch neighbourhood)", neg(&u_grad)),
            ("patch depth d", neg(&depth_values)),
        ] {
            let pearson = pearson(&alpha, &u);
            opacity.push(Correlation {
                proxy: proxy.to_string(),
                pearson,
                ci95: fisher_interval(pearson, alpha.len()),
                patches: alpha.len(),
            });
        }
    }
    Ok(ProbeReport {
        checkpoint: checkpoint_dir.display().to_string(),
        dataset: train.data.root.display().to_string(),
        frames_fit: fit_n,
        frames_test: test_n,
        episodes_fit: fit_eps.len(),
        episodes_test: test_eps.len(),
        representations: names
            .iter()
            .zip(&rows)
            .map(|(n, r)| Representation { name: n.clone(), width: r.width })
            .collect(),
        scores,
        opacity,
    })
}

/// R_τ at τ = 1 for a batch of `b` observations: (B, N_r, d_c).
fn dacot_tokens(
    model: &GaussVla,
    obs: &gaussvla_model::ObservationCache,
    b: usize,
    device: &Device,
) -> RunResult<Tensor> {
    let cfg = model.config();
    let z = Tensor::zeros((b, cfg.horizon, cfg.action_dim), candle_core::DType::F32, device)?;
    let tau = Tensor::ones(b, candle_core::DType::F32, device)?;
    let out = model.velocity(obs, &z, &tau)?;
    out.dacot_tokens.ok_or_else(|| RunError("the model has no DA-CoT tokens".into()))
}

/// A target's values for every frame of the dataset.
struct Columns {
    width: usize,
    values: Vec<f64>,
}

fn target_values(source: &SampleSource, target: &ProbeTarget) -> RunResult<Columns> {
    let frames = source.dataset.info.total_frames;
    let slice = |s: &FeatureSlice| -> RunResult<Vec<Vec<f64>>> {
        let width = source.dataset.feature(&s.feature)?.width();
        if s.to > width {
            return Err(RunError(format!(
                "probe target `{}`: feature `{}` has {width} values, the range {}:{} does not fit",
                target.label, s.feature, s.from, s.to
            )));
        }
        let values = source.dataset.read_feature(&s.feature)?;
        Ok((0..frames)
            .map(|f| values[f * width + s.from..f * width + s.to].iter().map(|v| *v as f64).collect())
            .collect())
    };
    let rows: Vec<Vec<f64>> = match &target.expr {
        TargetExpr::Slice(s) => slice(s)?,
        TargetExpr::Distance(a, b) => slice(a)?
            .iter()
            .zip(slice(b)?)
            .map(|(p, q)| vec![p.iter().zip(&q).map(|(x, y)| (x - y).powi(2)).sum::<f64>().sqrt()])
            .collect(),
    };
    let width = rows.first().map_or(0, Vec::len);
    Ok(Columns { width, values: rows.into_iter().flatten().collect() })
}

/// u∇ of one image: |∇d| on the G×G patch-depth grid (central differences, one-sided at the
/// border), averaged over each patch's 3×3 neighbourhood within the grid.
pub fn depth_gradient_proxy(depth: &[f64], grid: usize) -> Vec<f64> {
    let at = |i: usize, j: usize| depth[i * grid + j];
    let diff = |lo: f64, hi: f64, span: usize| (hi - lo) / span.max(1) as f64;
    let mut magnitude = vec![0.0; grid * grid];
    for i in 0..grid {
        for j in 0..grid {
            let (j0, j1) = (j.saturating_sub(1), (j + 1).min(grid - 1));
            let (i0, i1) = (i.saturating_sub(1), (i + 1).min(grid - 1));
            let gx = diff(at(i, j0), at(i, j1), j1 - j0);
            let gy = diff(at(i0, j), at(i1, j), i1 - i0);
            magnitude[i * grid + j] = (gx * gx + gy * gy).sqrt();
        }
    }
    let mut out = vec![0.0; grid * grid];
    for i in 0..grid {
        for j in 0..grid {
            let (mut sum, mut n) = (0.0, 0);
            for a in i.saturating_sub(1)..=(i + 1).min(grid - 1) {
                for b in j.saturating_sub(1)..=(j + 1).min(grid - 1) {
                    sum += magnitude[a * grid + b];
                    n += 1;
                }
            }
            out[i * grid + j] = sum / n as f64;
        }
    }
    out
}

/// Pearson's correlation of two equally long series (NaN when either is constant).
pub fn pearson(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len().min(b.len()) as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    sab / (saa * sbb).sqrt()
}

/// 95% interval of a correlation by Fisher's z.
pub fn fisher_interval(r: f64, n: usize) -> (f64, f64) {
    if n < 4 || !r.is_finite() {
        return (f64::NAN, f64::NAN);
    }
    let z = r.clamp(-0.999_999, 0.999_999).atanh();
    let half = 1.959964 / ((n - 3) as f64).sqrt();
    ((z - half).tanh(), (z + half).tanh())
}

/// A ridge regression on standardised features, with an unpenalised intercept per output.
pub struct Ridge {
    mean_x: Vec<f64>,
    scale_x: Vec<f64>,
    mean_y: Vec<f64>,
    /// (d, k) weights on the standardised features.
    weights: Vec<Vec<f64>>,
}

impl Ridge {
    /// Fits rows `rows` (indices into `x`, `y`) with penalty λ = `factor` · n.
    #[allow(clippy::needless_range_loop)] // the triangle of XᵀX, indexed as written
    pub fn fit<'a>(
        rows: &[usize],
        x: &dyn Fn(usize) -> &'a [f64],
        y: &dyn Fn(usize) -> &'a [f64],
        factor: f64,
    ) -> RunResult<Self> {
        let n = rows.len();
        if n == 0 {
            return Err(RunError("a probe needs at least one frame to fit".into()));
        }
        let (d, k) = (x(rows[0]).len(), y(rows[0]).len());
        let mean = |f: &dyn Fn(usize) -> &'a [f64], w: usize| -> Vec<f64> {
            let mut m = vec![0.0; w];
            for &r in rows {
                for (a, v) in m.iter_mut().zip(f(r)) {
                    *a += v / n as f64;
                }
            }
            m
        };
        let (mean_x, mean_y) = (mean(x, d), mean(y, k));
        let mut scale_x = vec![0.0; d];
        for &r in rows {
            for (s, (v, m)) in scale_x.iter_mut().zip(x(r).iter().zip(&mean_x)) {
                *s += (v - m).powi(2) / n as f64;
            }
        }
        let scale_x: Vec<f64> = scale_x.iter().map(|v| v.sqrt().max(1e-12)).collect();
        let standard = |r: usize| -> Vec<f64> {
            x(r).iter().zip(&mean_x).zip(&scale_x).map(|((v, m), s)| (v - m) / s).collect()
        };
        // (XᵀX + λI) W = XᵀY
        let lambda = factor * n as f64;
        let mut gram = vec![vec![0.0; d]; d];
        let mut rhs = vec![vec![0.0; k]; d];
        for &r in rows {
            let xs = standard(r);
            let ys: Vec<f64> = y(r).iter().zip(&mean_y).map(|(v, m)| v - m).collect();
            for a in 0..d {
                for b in a..d {
                    gram[a][b] += xs[a] * xs[b];
                }
                for (c, yv) in ys.iter().enumerate() {
                    rhs[a][c] += xs[a] * yv;
                }
            }
        }
        for a in 0..d {
            for b in 0..a {
                gram[a][b] = gram[b][a];
            }
            gram[a][a] += lambda;
        }
        let weights = solve_spd(gram, rhs)
            .ok_or_else(|| RunError("the probe's normal equations are singular".into()))?;
        Ok(Self { mean_x, scale_x, mean_y, weights })
    }

    pub fn predict(&self, x: &[f64]) -> Vec<f64> {
        let xs: Vec<f64> =
            x.iter().zip(&self.mean_x).zip(&self.scale_x).map(|((v, m), s)| (v - m) / s).collect();
        self.mean_y
            .iter()
            .enumerate()
            .map(|(c, m)| m + xs.iter().zip(&self.weights).map(|(v, w)| v * w[c]).sum::<f64>())
            .collect()
    }

    /// R² on `rows`, averaged over the outputs (1 − SS_res/SS_tot about the rows' own mean;
    /// NaN for an output constant over the rows).
    pub fn r2<'a>(
        &self,
        rows: &[usize],
        x: &dyn Fn(usize) -> &'a [f64],
        y: &dyn Fn(usize) -> &'a [f64],
    ) -> f64 {
        let k = self.mean_y.len();
        let n = rows.len() as f64;
        let mut mean = vec![0.0; k];
        for &r in rows {
            for (m, v) in mean.iter_mut().zip(y(r)) {
                *m += v / n;
            }
        }
        let (mut res, mut tot) = (vec![0.0; k], vec![0.0; k]);
        for &r in rows {
            let p = self.predict(x(r));
            for c in 0..k {
                res[c] += (y(r)[c] - p[c]).powi(2);
                tot[c] += (y(r)[c] - mean[c]).powi(2);
            }
        }
        (0..k).map(|c| 1.0 - res[c] / tot[c]).sum::<f64>() / k as f64
    }
}

/// Solves A·X = B for a symmetric positive definite A by Cholesky; None if A is not.
#[allow(clippy::needless_range_loop)] // triangular factor and substitutions, indexed as written
fn solve_spd(mut a: Vec<Vec<f64>>, b: Vec<Vec<f64>>) -> Option<Vec<Vec<f64>>> {
    let d = a.len();
    for j in 0..d {
        let mut diag = a[j][j];
        for p in 0..j {
            diag -= a[j][p] * a[j][p];
        }
        if diag <= 0.0 || !diag.is_finite() {
            return None;
        }
        a[j][j] = diag.sqrt();
        for i in j + 1..d {
            let mut v = a[i][j];
            for p in 0..j {
                v -= a[i][p] * a[j][p];
            }
            a[i][j] = v / a[j][j];
        }
    }
    let k = b.first().map_or(0, Vec::len);
    let mut x = b;
    for c in 0..k {
        for i in 0..d {
            let mut v = x[i][c];
            for p in 0..i {
                v -= a[i][p] * x[p][c];
            }
            x[i][c] = v / a[i][i];
        }
        for i in (0..d).rev() {
            let mut v = x[i][c];
            for p in i + 1..d {
                v -= a[p][i] * x[p][c];
            }
            x[i][c] = v / a[i][i];
        }
    }
    Some(x)
}

impl ProbeReport {
    /// The report as markdown: one row per target, one column per representation, then the
    /// opacity correlations.
    pub fn markdown(&self) -> String {
        let mut out = format!(
            "Linear-probe R² (held-out frames: {} frames of {} episodes; fitted on {} frames of {} episodes)\n\n",
            self.frames_test, self.episodes_test, self.frames_fit, self.episodes_fit
        );
        out += "| probe target |";
        for r in &self.representations {
            out += &format!(" {} ({}) |", r.name, r.width);
        }
        out += "\n|---|";
        out += &"---:|".repeat(self.representations.len());
        out += "\n";
        let mut targets: Vec<&str> = Vec::new();
        for s in &self.scores {
            if !targets.contains(&s.target.as_str()) {
                targets.push(&s.target);
            }
        }
        for t in targets {
            out += &format!("| {t} |");
            for r in &self.representations {
                let s = self.scores.iter().find(|s| s.target == t && s.representation == r.name);
                out += &match s {
                    Some(s) => format!(" {:.2} |", s.r2),
                    None => " — |".to_string(),
                };
            }
            out += "\n";
        }
        if !self.opacity.is_empty() {
            out += "\nOpacity α against depth-uncertainty proxies (higher α ⇔ lower uncertainty)\n\n";
            out +=
                "| proxy u | Pearson ρ(α, −u) | 95% interval (Fisher z) | patches |\n|---|---:|---:|---:|\n";
            for c in &self.opacity {
                out += &format!(
                    "| {} | {:+.3} | [{:+.3}, {:+.3}] | {} |\n",
                    c.proxy, c.pearson, c.ci95.0, c.ci95.1, c.patches
                );
            }
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ridge_recovers_a_linear_map_and_scores_noise_near_zero() {
        let n = 400;
        let mut state = 7u64;
        let mut uniform = move || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let x: Vec<Vec<f64>> = (0..n).map(|_| (0..5).map(|_| uniform()).collect()).collect();
        let linear: Vec<Vec<f64>> = x.iter().map(|r| vec![3.0 * r[0] - 2.0 * r[3] + 1.0, r[1]]).collect();
        let noise: Vec<Vec<f64>> = (0..n).map(|_| vec![uniform()]).collect();
        let (fit, test): (Vec<usize>, Vec<usize>) = (0..n).partition(|i| i % 5 != 0);
        let xf = |i: usize| x[i].as_slice();
        let ridge = Ridge::fit(&fit, &xf, &|i| linear[i].as_slice(), 1e-6).unwrap();
        let r2 = ridge.r2(&test, &xf, &|i| linear[i].as_slice());
        assert!(r2 > 0.999, "{r2}");
        let p = ridge.predict(&[0.1, 0.2, 0.0, -0.1, 0.0]);
        assert!((p[0] - (0.3 + 0.2 + 1.0)).abs() < 1e-3 && (p[1] - 0.2).abs() < 1e-3, "{p:?}");
        let ridge = Ridge::fit(&fit, &xf, &|i| noise[i].as_slice(), 1e-6).unwrap();
        let r2 = ridge.r2(&test, &xf, &|i| noise[i].as_slice());
        assert!(r2 < 0.1, "{r2}");
        // A large penalty shrinks to the mean: R² near 0, never the fit of a linear map.
        let ridge = Ridge::fit(&fit, &xf, &|i| linear[i].as_slice(), 1e6).unwrap();
        assert!(ridge.r2(&test, &xf, &|i| linear[i].as_slice()).abs() < 0.05);
    }

    #[test]
    fn pearson_and_its_interval() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert!((pearson(&a, &[2.0, 4.0, 6.0, 8.0, 10.0]) - 1.0).abs() < 1e-12);
        assert!((pearson(&a, &[5.0, 4.0, 3.0, 2.0, 1.0]) + 1.0).abs() < 1e-12);
        // r = 0.8 over n = 100: tanh(atanh(0.8) ± 1.96/√97) = [0.716, 0.861].
        let (lo, hi) = fisher_interval(0.8, 100);
        assert!((lo - 0.7159).abs() < 1e-3 && (hi - 0.8610).abs() < 1e-3, "{lo} {hi}");
    }

    #[test]
    fn the_depth_gradient_proxy_is_zero_on_planes_of_constant_depth_and_peaks_at_edges() {
        let grid = 4;
        assert!(depth_gradient_proxy(&[1.5; 16], grid).iter().all(|v| *v == 0.0));
        // A ramp in x of slope 0.1 per patch: |∇d| = 0.1 everywhere.
        let ramp: Vec<f64> = (0..16).map(|i| 0.1 * (i % grid) as f64).collect();
        assert!(depth_gradient_proxy(&ramp, grid).iter().all(|v| (v - 0.1).abs() < 1e-12));
        // A step between columns 1 and 2: the proxy is largest next to it.
        let step: Vec<f64> = (0..16).map(|i| if i % grid < 2 { 1.0 } else { 2.0 }).collect();
        let u = depth_gradient_proxy(&step, grid);
        assert!(u[1] > u[0] && u[2] > u[3], "{u:?}");
    }

    #[test]
    fn targets_parse_and_bad_ones_are_named() {
        let t = ProbeTarget::parse("hand=observation.state[0:3]").unwrap();
        assert_eq!(
            t.expr,
            TargetExpr::Slice(FeatureSlice { feature: "observation.state".into(), from: 0, to: 3 })
        );
        let d = ProbeTarget::parse("dist=|a[0:3]-b[3:6]|").unwrap();
        assert!(matches!(d.expr, TargetExpr::Distance(ref a, ref b) if a.feature == "a" && b.from == 3));
        assert_eq!(ProbeTarget::metaworld().len(), 4);
        for bad in ["no-equals", "x=feature", "x=f[3:1]", "x=|a[0:3]-b[0:2]|", "x=f[a:2]"] {
            assert!(ProbeTarget::parse(bad).is_err(), "{bad}");
        }
    }
}
