//! Expected-photon biplane frames of point emitters: the two channels' PSF models, the channel transform
//! and the photon split, and the frame layout of a setup.

use ndarray::Array2;
use serde::{Deserialize, Serialize};

use crate::instrument::psf::{PsfModel, PsfScratch};
use crate::instrument::setup::Setup;
use crate::instrument::simulate::{bad, pupil_from_setup, ChannelTransform, SimError};
use crate::util::geometry::Rect;

/// One point emitter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Emitter {
    /// Reference-channel position x (nm, geometric, no cubic-mask translation).
    pub x_nm: f64,
    /// Reference-channel position y (nm).
    pub y_nm: f64,
    /// Depth (nm, calibration axial coordinates; defocus in channel c = z − focus_offset(c)).
    pub z_nm: f64,
    /// Detected photons, total over both channels.
    pub photons: f64,
}

/// Renders expected-photon biplane frames for one instrument.
pub struct BiplaneRenderer {
    pub(super) models: [PsfModel; 2],
    pub(super) offsets_nm: [f64; 2],
    rects: [Rect; 2],
    frame: (usize, usize),
    pixel_nm: f64,
    transform: ChannelTransform,
    /// Fraction of photons in channel 1 (the rest in channel 2).
    pub(super) split: f64,
}

/// Per-thread scratch for [`BiplaneRenderer`].
pub struct RenderScratch {
    psf: [PsfScratch; 2],
    chan: [Vec<f64>; 2],
}

impl BiplaneRenderer {
    /// Plan the renderer for a frame of `frame_width × frame_height` px holding the setup's two regions, emitters
    /// with depths in `[z_min_nm, z_max_nm]`, and the channel transform.
    ///
    /// # Errors
    /// Regions that do not fit the frame, or PSF planning errors.
    pub fn new(
        setup: &Setup,
        frame_width: usize,
        frame_height: usize,
        z_min_nm: f64,
        z_max_nm: f64,
        transform: ChannelTransform,
    ) -> Result<Self, SimError> {
        let rects = setup
            .channel_rects(frame_width, frame_height)
            .map_err(|e| SimError::Parameter {
                name: "setup.channels",
                problem: e.to_string(),
            })?;
        let p = setup.pixel_size_nm;
        let base = pupil_from_setup(setup);
        let offsets_nm = [
            setup.channels[0].focus_offset_nm,
            setup.channels[1].focus_offset_nm,
        ];
        let m1 = PsfModel::new(
            &base,
            p,
            z_min_nm - offsets_nm[0],
            z_max_nm - offsets_nm[0],
            0,
        )?;
        // Channel 2: mask rotated by the transform's rotation, pixels covering p/scale of object space.
        let rot = transform.affine.rotation_rad();
        let scale = transform.affine.mean_scale();
        if !(scale.is_finite() && scale > 0.5 && scale < 2.0) {
            return bad("channel transform", format!("scale {scale} out of range"));
        }
        let mut p2 = base;
        p2.cubic_angle_rad += rot;
        let m2 = PsfModel::new(
            &p2,
            p / scale,
            z_min_nm - offsets_nm[1],
            z_max_nm - offsets_nm[1],
            0,
        )?;
        Ok(Self {
            models: [m1, m2],
            offsets_nm,
            rects,
            frame: (frame_width, frame_height),
            pixel_nm: p,
            transform,
            split: 0.5,
        })
    }

    /// The two channel regions in the frame.
    pub fn rects(&self) -> [Rect; 2] {
        self.rects
    }

    /// The channel transform.
    pub fn transform(&self) -> &ChannelTransform {
        &self.transform
    }

    /// The two PSF models (channel 1, channel 2).
    pub fn models(&self) -> &[PsfModel; 2] {
        &self.models
    }

    /// Allocate per-thread scratch.
    pub fn scratch(&self) -> RenderScratch {
        let n = |r: &Rect| vec![0.0; r.width * r.height];
        RenderScratch {
            psf: [self.models[0].scratch(), self.models[1].scratch()],
            chan: [n(&self.rects[0]), n(&self.rects[1])],
        }
    }

    /// Where an emitter at reference position `(x, y)` appears in channel 2's coordinates (nm), geometric.
    pub fn channel2_position(&self, x_nm: f64, y_nm: f64) -> (f64, f64) {
        self.transform.apply(x_nm, y_nm)
    }

    /// Expected photons per pixel (full frame, rows = y) for `emitters` on a uniform `background` (photons per
    /// pixel per channel). Emitters sharing a depth share one PSF spectrum.
    pub fn render_frame(
        &self,
        emitters: &[Emitter],
        background: f64,
        s: &mut RenderScratch,
        out: &mut Array2<f64>,
    ) -> Result<(), SimError> {
        if out.dim() != (self.frame.1, self.frame.0) {
            return bad(
                "frame",
                format!("buffer {:?} does not match the frame", out.dim()),
            );
        }
        let scale = self.transform.affine.mean_scale();
        for c in 0..2 {
            s.chan[c].iter_mut().for_each(|v| *v = background);
            let local = Rect {
                x: 0,
                y: 0,
                width: self.rects[c].width,
                height: self.rects[c].height,
            };
            let mut last: Option<(f64, crate::instrument::psf::PsfSpectrum)> = None;
            for e in emitters {
                let d = e.z_nm - self.offsets_nm[c];
                let spec = match last.take() {
                    Some((z, sp)) if z == e.z_nm => sp,
                    _ => self.models[c].spectrum(d, false, &mut s.psf[c]),
                };
                let share = if c == 0 { self.split } else { 1.0 - self.split };
                let (x, y) = if c == 0 {
                    (e.x_nm, e.y_nm)
                } else {
                    let (x2, y2) = self.transform.apply(e.x_nm, e.y_nm);
                    (x2 / scale, y2 / scale)
                };
                self.models[c].add_to_image(
                    &spec,
                    x,
                    y,
                    e.photons * share,
                    &local,
                    &mut s.psf[c],
                    &mut s.chan[c],
                )?;
                last = Some((e.z_nm, spec));
            }
            let r = self.rects[c];
            for row in 0..r.height {
                for col in 0..r.width {
                    out[(r.y + row, r.x + col)] = s.chan[c][row * r.width + col];
                }
            }
        }
        Ok(())
    }

    /// Frame size (width, height) in px.
    pub fn frame_size(&self) -> (usize, usize) {
        self.frame
    }

    /// Pixel size (nm).
    pub fn pixel_nm(&self) -> f64 {
        self.pixel_nm
    }

    /// Reference-channel area where an emitter's geometric position lies at least `margin_px` inside channel 1
    /// and whose mapped position lies at least `margin_px` inside channel 2 (test helper for layouts).
    pub fn inside(&self, x_nm: f64, y_nm: f64, margin_px: f64) -> bool {
        let p = self.pixel_nm;
        let m = margin_px * p;
        let ok = |x: f64, y: f64, r: &Rect| {
            x >= m && y >= m && x <= r.width as f64 * p - m && y <= r.height as f64 * p - m
        };
        let (x2, y2) = self.transform.apply(x_nm, y_nm);
        ok(x_nm, y_nm, &self.rects[0]) && ok(x2, y2, &self.rects[1])
    }
}

/// Frame size (width, height) holding two channel regions of `w × h` px as the setup lays them out (halves
/// side by side or stacked; explicit rectangles: their bounding box).
pub fn frame_size_for(setup: &Setup, w: usize, h: usize) -> Result<(usize, usize), SimError> {
    use crate::instrument::setup::RegionSpec;
    let mut fw = 0;
    let mut fh = 0;
    let mut halves_h = false;
    let mut halves_v = false;
    for ch in &setup.channels {
        match &ch.region {
            RegionSpec::Left | RegionSpec::Right => halves_h = true,
            RegionSpec::Top | RegionSpec::Bottom => halves_v = true,
            RegionSpec::Rect(r) => {
                if r.width != w || r.height != h {
                    return bad(
                        "--channel-px",
                        format!(
                            "setup region {}×{} px does not match --channel-px {w}x{h}",
                            r.width, r.height
                        ),
                    );
                }
                fw = fw.max(r.x + r.width);
                fh = fh.max(r.y + r.height);
            }
        }
    }
    if halves_h && halves_v {
        return bad(
            "setup.channels",
            "mixes left/right with top/bottom halves".into(),
        );
    }
    if halves_h {
        fw = fw.max(2 * w);
        fh = fh.max(h);
    } else if halves_v {
        fw = fw.max(w);
        fh = fh.max(2 * h);
    }
    Ok((fw, fh))
}
