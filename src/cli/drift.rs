//! `ckm drift LOCS --out CORRECTED`: 3D stage-drift correction ([`ckm::analysis::drift`]), and
//! `ckm merge LOCS --out MERGED`: blink merging ([`ckm::analysis::merge`]).
//!
//! Both read any table CKM reads (ThunderSTORM CSV, JSON, NDJSON) and write the format of `--out`'s
//! extension (CSV otherwise). `ckm drift` keeps every row, in order, with x, y, z corrected
//! (`measured − drift(frame)`); the run's report goes into the JSON table's metadata or a `<out>.json`
//! sidecar, and is printed.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use serde_json::{json, Value};

use ckm::analysis::drift::{
    apply, estimate, parse_drift_csv, picasso_drift_txt, write_drift_csv, Drift, DriftMethod,
    DriftParams, FiducialParams,
};
use ckm::analysis::merge::{merge, MergeParams};
use ckm::io::plot::{save_png, Plot, Series, Style, PALETTE};
use ckm::io::table::{LocTable, TableFormat};

use super::localize::sidecar;
use super::{finite, SetupArg};

/// `--method` of `ckm drift`.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum MethodArg {
    /// Cross-correlation bootstrap, then precision-weighted 3D overlap refinement with segment lengths
    /// chosen from the data (no tuning).
    Auto,
    /// Redundant cross-correlation of coarse segments only.
    Rcc,
    /// Beads or other emitters present in most frames.
    Fiducial,
}

/// Options of `ckm drift`.
#[derive(Args, Debug, Clone)]
pub struct DriftArgs {
    /// Localisation table (ThunderSTORM CSV, JSON or NDJSON).
    #[arg(value_name = "LOCS")]
    pub locs: PathBuf,
    /// Corrected table (format from the extension: .csv, .json, .ndjson; CSV otherwise).
    #[arg(long, value_name = "CORRECTED")]
    pub out: PathBuf,
    /// Drift trajectory: `frame,dx_nm,dy_nm,dz_nm`, one row per frame (1-based), relative to frame 1.
    #[arg(long, value_name = "drift.csv")]
    pub drift_out: Option<PathBuf>,
    /// The drift in Picasso's `_drift.txt` layout (`dx dy` in camera pixels, space separated).
    #[arg(long, value_name = "FILE")]
    pub picasso_drift_out: Option<PathBuf>,
    /// PNG plot of dx, dy, dz (nm) versus frame.
    #[arg(long, value_name = "drift.png")]
    pub plot: Option<PathBuf>,
    /// How the drift is estimated.
    #[arg(long, value_enum, default_value_t = MethodArg::Auto)]
    pub method: MethodArg,
    /// Apply this drift.csv instead of estimating (every frame of the table must be in it, no gaps).
    #[arg(long, value_name = "drift.csv", conflicts_with = "method")]
    pub apply: Option<PathBuf>,
    /// Lateral segment length (frames) instead of the one chosen from the data (auto only).
    #[arg(long)]
    pub segment_frames: Option<usize>,
    /// Largest drift between two coarse segments the cross-correlation searches (nm).
    #[arg(long, default_value_t = 1000.0, value_parser = finite)]
    pub max_shift_nm: f64,
    /// A lateral drift precision worse than this (nm) is an error, not a correction.
    #[arg(long, default_value_t = 10.0, value_parser = finite)]
    pub max_precision_xy_nm: f64,
    /// An axial drift precision worse than this (nm) is an error, not a correction.
    #[arg(long, default_value_t = 40.0, value_parser = finite)]
    pub max_precision_z_nm: f64,
    /// Fiducial method: fraction of the frames an emitter must be present in.
    #[arg(long, default_value_t = 0.5, value_parser = finite)]
    pub fiducial_min_presence: f64,
    /// Fiducial method: largest lateral step between two localisations of one fiducial (nm).
    #[arg(long, default_value_t = 200.0, value_parser = finite)]
    pub fiducial_max_distance_nm: f64,
    /// Pixel size for --picasso-drift-out comes from the setup (default: the built-in instrument).
    #[command(flatten)]
    pub setup: SetupArg,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Options of `ckm merge`.
#[derive(Args, Debug, Clone)]
pub struct MergeArgs {
    /// Localisation table (ThunderSTORM CSV, JSON or NDJSON), drift-corrected.
    #[arg(value_name = "LOCS")]
    pub locs: PathBuf,
    /// Merged table (format from the extension; CSV otherwise), with `n_frames` and `n_locs` columns.
    #[arg(long, value_name = "MERGED")]
    pub out: PathBuf,
    /// Lateral linking distance (nm), or `auto`: a 99.9 % χ² gate from the uncertainty columns.
    #[arg(long, default_value = "auto", value_parser = parse_distance)]
    pub max_distance_nm: Distance,
    /// Dark frames allowed inside one event.
    #[arg(long, default_value_t = 1)]
    pub max_gap_frames: u32,
}

/// `--max-distance-nm` value.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Distance {
    /// From the uncertainty columns.
    Auto,
    /// A fixed lateral distance (nm).
    Nm(f64),
}

fn parse_distance(s: &str) -> Result<Distance, String> {
    if s.trim().eq_ignore_ascii_case("auto") {
        return Ok(Distance::Auto);
    }
    let v = finite(s)?;
    if v <= 0.0 {
        return Err(format!("must be > 0 or auto, got {s}"));
    }
    Ok(Distance::Nm(v))
}

fn read_table(path: &Path) -> Result<LocTable> {
    ckm::io::table::read_path(path).with_context(|| format!("reading {}", path.display()))
}

fn out_format(path: &Path) -> TableFormat {
    TableFormat::from_path(path).unwrap_or(TableFormat::Csv)
}

/// Writes `table` (with `extra` columns) and its metadata: inside a JSON table, else a `<out>.json`
/// sidecar.
fn write_table(path: &Path, table: &LocTable, extra: &[(&str, Vec<f64>)]) -> Result<()> {
    let format = out_format(path);
    ckm::util::write_atomic_with(path, |w| {
        ckm::io::table::write_with_extra(table, w, format, extra)
    })
    .with_context(|| format!("writing {}", path.display()))?;
    if format != TableFormat::Json {
        super::write_json(&sidecar(path), &table.metadata)?;
    }
    Ok(())
}

/// `metadata` of the input with `key` set to `value` (an object is made if it is not one).
fn with_key(metadata: &Value, key: &str, value: Value) -> Value {
    let mut m = match metadata {
        Value::Object(o) => o.clone(),
        _ => serde_json::Map::new(),
    };
    m.insert(key.to_owned(), value);
    Value::Object(m)
}

/// PNG plot of the three drift components.
pub fn plot_drift(drift: &Drift, path: &Path, title: &str) -> Result<()> {
    let series = [
        ("dx", &drift.dx_nm),
        ("dy", &drift.dy_nm),
        ("dz", &drift.dz_nm),
    ]
    .into_iter()
    .enumerate()
    .map(|(k, (name, v))| Series {
        name: name.into(),
        points: v
            .iter()
            .enumerate()
            .map(|(f, &d)| ((f + 1) as f64, d))
            .collect(),
        style: Style::Line,
        color: PALETTE[k],
    })
    .collect();
    let plot = Plot {
        title: title.into(),
        x_label: "frame".into(),
        y_label: "drift [nm]".into(),
        series,
    };
    save_png(&plot, path).with_context(|| format!("writing {}", path.display()))
}

/// Run `ckm drift`.
pub fn run(a: DriftArgs) -> Result<()> {
    let table = read_table(&a.locs)?;
    let mut rows = table.rows;
    let n_rows = rows.len();
    let (drift, report) = if let Some(path) = &a.apply {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let d = parse_drift_csv(&text).with_context(|| format!("in {}", path.display()))?;
        let report = json!({"method": "apply", "drift_file": path.display().to_string(),
                            "n_frames": d.n_frames(), "drift_range_nm": d.range_nm()});
        (d, report)
    } else {
        let p = DriftParams {
            method: match a.method {
                MethodArg::Auto => DriftMethod::Auto,
                MethodArg::Rcc => DriftMethod::Rcc,
                MethodArg::Fiducial => DriftMethod::Fiducial,
            },
            max_shift_nm: a.max_shift_nm,
            segment_frames: a.segment_frames,
            max_precision_nm: [a.max_precision_xy_nm, a.max_precision_z_nm],
            fiducial: FiducialParams {
                max_distance_nm: a.fiducial_max_distance_nm,
                min_presence: a.fiducial_min_presence,
                ..FiducialParams::default()
            },
        };
        let est = estimate(&rows, &p).with_context(|| format!("drift of {}", a.locs.display()))?;
        let report = est.report();
        if !a.json {
            let c = &est.choices;
            eprintln!(
                "drift ({:?}): {} localisations used of {n_rows}, {} frames, {:.2} per frame",
                est.method, c.n_used, c.n_frames, c.localizations_per_frame
            );
            if est.method == DriftMethod::Auto {
                eprintln!(
                    "  chose: {} coarse segments, segments of {} frames (x, y) and {} frames (z), \
                     {} + {} iterations",
                    c.coarse_segments,
                    c.segment_frames_xy,
                    c.segment_frames_z,
                    c.iterations.0,
                    c.iterations.1
                );
            }
            if est.method == DriftMethod::Fiducial {
                eprintln!("  fiducials: {}", c.fiducials);
            }
            let r = est.drift.range_nm();
            println!(
                "drift range {:.1} / {:.1} / {:.1} nm, precision {:.2} / {:.2} / {:.2} nm (x / y / z)",
                r[0], r[1], r[2], est.precision_nm[0], est.precision_nm[1], est.precision_nm[2]
            );
            for w in &est.warnings {
                eprintln!("warning: {w}");
            }
        }
        (est.drift, report)
    };
    apply(&mut rows, &drift).context("applying the drift")?;
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    }
    let out = LocTable {
        rows,
        metadata: with_key(&table.metadata, "drift", report),
    };
    write_table(&a.out, &out, &[])?;
    if let Some(p) = &a.drift_out {
        ckm::util::write_atomic(p, write_drift_csv(&drift).as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = &a.picasso_drift_out {
        let px = a.setup.load()?.pixel_size_nm;
        ckm::util::write_atomic(p, picasso_drift_txt(&drift, px).as_bytes())
            .with_context(|| format!("writing {}", p.display()))?;
    }
    if let Some(p) = &a.plot {
        plot_drift(&drift, p, "drift (corrected = measured - drift)")?;
    }
    Ok(())
}

/// Run `ckm merge`.
pub fn run_merge(a: MergeArgs) -> Result<()> {
    let table = read_table(&a.locs)?;
    let p = MergeParams {
        max_distance_nm: match a.max_distance_nm {
            Distance::Auto => None,
            Distance::Nm(d) => Some(d),
        },
        max_gap_frames: a.max_gap_frames,
        to_last: false,
    };
    let m = merge(&table.rows, &p).with_context(|| format!("merging {}", a.locs.display()))?;
    if table.rows.is_empty() {
        bail!("{} has no localisations", a.locs.display());
    }
    let report = json!({
        "input_rows": table.rows.len(),
        "events": m.rows.len(),
        "max_distance_nm": match a.max_distance_nm { Distance::Auto => json!("auto"), Distance::Nm(d) => json!(d) },
        "max_gap_frames": a.max_gap_frames,
    });
    println!(
        "{} localisations merged into {} events ({:.2} per event)",
        table.rows.len(),
        m.rows.len(),
        table.rows.len() as f64 / m.rows.len().max(1) as f64
    );
    let extra = [
        (
            "n_frames",
            m.n_frames.iter().map(|&v| f64::from(v)).collect(),
        ),
        ("n_locs", m.n_locs.iter().map(|&v| f64::from(v)).collect()),
    ];
    let out = LocTable {
        rows: m.rows,
        metadata: with_key(&table.metadata, "merge", report),
    };
    write_table(&a.out, &out, &extra)
}
