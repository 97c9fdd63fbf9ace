//! Importing an existing profile directory (`calib/README.md`), as `POST /v1/calibrations:import` receives
//! it: a tarball (`application/x-tar`, optionally gzip-compressed) or multipart file fields, unpacked and
//! validated fully in a temporary directory before the route moves it into place as a `done` calibration.
//!
//! Safety rules for tarballs: only regular files whose name is one of [`PROFILE_FILES`] are accepted, either at
//! the top level or inside one common top-level directory (`demo/profile.json`); an absolute path, a `..`
//! component, deeper nesting, a symlink, hard link or device, an unknown or repeated file name, an entry
//! larger than the upload limit or a total unpacked size above it is refused (422, or 413 for sizes).
//! Nothing from the archive becomes a path: files are written under their names from [`PROFILE_FILES`].
//!
//! Validation: [`Profile::load`] (schema, PSF sizes, plane counts, channel maps), a [`Localizer`] built
//! from the profile with default options, and `fiducials.csv` parsed against the profile's planes.

use std::io::Read;
use std::path::{Component, Path};

use super::error::ApiError;
use crate::localize::{LocalizeParams, Localizer};
use crate::profile::{Profile, ProfileError};

/// The files of a profile directory; an import must contain each exactly once and nothing else.
pub const PROFILE_FILES: [&str; 7] = [
    "profile.json",
    "psf_focus_1.tif",
    "psf_focus_2.tif",
    "psf_stack_1.tif",
    "psf_stack_2.tif",
    "plane_maps.json",
    "fiducials.csv",
];

/// The entry of [`PROFILE_FILES`] equal to `name`.
pub(crate) fn known(name: &str) -> Option<&'static str> {
    PROFILE_FILES.iter().copied().find(|k| *k == name)
}

/// Printable text of an archive's message or name: control characters and non-ASCII escaped, at most
/// 200 characters (a binary archive never echoes raw bytes).
fn printable(s: &str) -> String {
    let mut out: String = s
        .chars()
        .flat_map(|c| {
            if c.is_ascii_graphic() || c == ' ' {
                vec![c]
            } else {
                c.escape_default().collect()
            }
        })
        .take(200)
        .collect();
    if out.len() == 200 {
        out.push('…');
    }
    out
}

fn bad_tar(e: impl std::fmt::Display) -> ApiError {
    ApiError::Unprocessable(format!(
        "malformed tar archive: {}",
        printable(&e.to_string())
    ))
}

/// Copy exactly `size` bytes of an archive entry to `out`: a read error is a malformed archive (422), a
/// write error the server's (507 for a full disk, else 500). Returns the bytes copied.
fn copy_entry(src: &mut impl Read, out: &mut std::fs::File, size: u64) -> Result<u64, ApiError> {
    use std::io::Write;
    let mut buf = vec![0u8; 64 * 1024];
    let mut n = 0u64;
    while n < size {
        let want = buf.len().min((size - n) as usize);
        let got = src.read(&mut buf[..want]).map_err(bad_tar)?;
        if got == 0 {
            break;
        }
        out.write_all(&buf[..got])?;
        n += got as u64;
    }
    Ok(n)
}

/// Unpack a (possibly gzip-compressed) tar of a profile directory into `dir` with the rules of the module
/// documentation; `limit` bounds each entry and the total unpacked size (bytes).
///
/// # Errors
/// 422 for a malformed or unsafe archive, 413 for oversized content, 500 for local I/O failures.
pub fn unpack_profile<R: std::io::BufRead>(
    mut r: R,
    dir: &Path,
    limit: u64,
) -> Result<(), ApiError> {
    let gz = r.fill_buf()?.starts_with(&[0x1f, 0x8b]);
    let reader: Box<dyn Read> = if gz {
        Box::new(flate2::bufread::MultiGzDecoder::new(r))
    } else {
        Box::new(r)
    };
    let mut ar = tar::Archive::new(reader);
    let mut prefix: Option<Option<String>> = None;
    let mut seen: Vec<&'static str> = Vec::new();
    let mut total = 0u64;
    for e in ar.entries().map_err(bad_tar)? {
        let mut e = e.map_err(bad_tar)?;
        let et = e.header().entry_type();
        if et.is_pax_global_extensions() {
            continue;
        }
        let raw = e.path().map_err(bad_tar)?.into_owned();
        let shown = printable(&raw.display().to_string());
        let mut parts: Vec<String> = Vec::new();
        for c in raw.components() {
            match c {
                Component::Normal(s) => parts.push(s.to_string_lossy().into_owned()),
                Component::CurDir => {}
                Component::ParentDir | Component::RootDir | Component::Prefix(_) => {
                    return Err(ApiError::Unprocessable(format!(
                        "tar entry {shown:?}: absolute paths and '..' are not allowed"
                    )))
                }
            }
        }
        if et.is_dir() {
            if parts.len() > 1 {
                return Err(ApiError::Unprocessable(format!(
                    "tar entry {shown:?}: a profile has at most one directory level"
                )));
            }
            continue;
        }
        if !(et.is_file() || et.is_contiguous()) {
            return Err(ApiError::Unprocessable(format!(
                "tar entry {shown:?}: only regular files are allowed (no symlinks, links or devices)"
            )));
        }
        let (pre, name) = match parts.as_slice() {
            [n] => (None, n.clone()),
            [d, n] => (Some(d.clone()), n.clone()),
            _ => {
                return Err(ApiError::Unprocessable(format!(
                    "tar entry {shown:?}: expected the profile's files at the top level or in one directory"
                )))
            }
        };
        match &prefix {
            None => prefix = Some(pre),
            Some(p) if *p == pre => {}
            Some(_) => {
                return Err(ApiError::Unprocessable(format!(
                    "tar entry {shown:?}: all files must be in the same directory"
                )))
            }
        }
        let Some(k) = known(&name) else {
            return Err(ApiError::Unprocessable(format!(
                "tar entry {shown:?}: unexpected file; a profile consists of {}",
                PROFILE_FILES.join(", ")
            )));
        };
        if seen.contains(&k) {
            return Err(ApiError::Unprocessable(format!(
                "tar entry {shown:?}: {k} appears twice"
            )));
        }
        seen.push(k);
        // The declared size is checked before anything is written; the copy never goes beyond it, so a
        // compressed archive cannot unpack to more than `limit` whatever it claims.
        let size = e.header().size().map_err(bad_tar)?;
        if size > limit || total + size > limit {
            return Err(ApiError::PayloadTooLarge(format!(
                "tar entry {shown:?} ({size} bytes) would take the unpacked profile over the server's \
                 limit of {limit} bytes"
            )));
        }
        let out = dir.join(k);
        let mut f = std::fs::File::create(&out)?;
        let n = copy_entry(&mut e, &mut f, size)?;
        if n != size {
            return Err(bad_tar(format!(
                "entry {shown:?} is truncated ({n} of {size} bytes)"
            )));
        }
        f.sync_all()?;
        total += size;
    }
    if seen.is_empty() {
        return Err(ApiError::Unprocessable(
            "the tar archive holds no profile files".into(),
        ));
    }
    Ok(())
}

/// Check that `dir` holds a complete, usable profile: every file of [`PROFILE_FILES`], TIFFs that decode
/// to at most `max_decoded` bytes (f32) each (checked from their headers before [`Profile::load`] decodes
/// them), loadable by [`Profile::load`], a localiser can be built from it, and `fiducials.csv` parses
/// and fits its planes.
///
/// # Errors
/// [`ApiError::Unprocessable`] naming the first problem (paths shown relative to the profile), 413 for a
/// TIFF over `max_decoded`.
pub fn validate_profile_dir(dir: &Path, max_decoded: usize) -> Result<Profile, ApiError> {
    let missing: Vec<&str> = PROFILE_FILES
        .iter()
        .copied()
        .filter(|f| !dir.join(f).is_file())
        .collect();
    if !missing.is_empty() {
        return Err(ApiError::Unprocessable(format!(
            "the profile is incomplete: missing {}",
            missing.join(", ")
        )));
    }
    let strip = |s: String| {
        s.replace(&format!("{}/", dir.display()), "")
            .replace(&dir.display().to_string(), "profile")
    };
    for name in PROFILE_FILES.iter().filter(|n| n.ends_with(".tif")) {
        let path = dir.join(name);
        let bad = |e: crate::io::tiff::TiffError| {
            ApiError::Unprocessable(format!("invalid profile: {name}: {}", strip(e.to_string())))
        };
        let limits = crate::io::tiff::ReadLimits::default();
        let r = crate::io::tiff::FrameReader::open_with_limits(&path, limits).map_err(bad)?;
        let file = std::fs::File::open(&path)?;
        let n = crate::io::tiff::count_frames_in(&mut std::io::BufReader::new(file), &limits)
            .map_err(bad)?;
        let bytes = (r.width() as u128) * (r.height() as u128) * (n as u128) * 4;
        if bytes > max_decoded as u128 {
            return Err(ApiError::PayloadTooLarge(format!(
                "{name} ({n} planes of {}×{} px) decodes to more than the server's limit of {} MiB",
                r.width(),
                r.height(),
                max_decoded / (1024 * 1024)
            )));
        }
    }
    let profile = Profile::load(dir).map_err(|e| match e {
        ProfileError::Io { source, .. } if source.kind() != std::io::ErrorKind::InvalidData => {
            ApiError::internal(source)
        }
        e => ApiError::Unprocessable(format!("invalid profile: {}", strip(e.to_string()))),
    })?;
    Localizer::new(&profile, &LocalizeParams::default()).map_err(|e| {
        ApiError::Unprocessable(format!(
            "the profile cannot be used for localisation: {}",
            strip(e.to_string())
        ))
    })?;
    let rows = crate::analysis::calibration_plots::read_fiducials(&dir.join("fiducials.csv"))
        .map_err(|e| ApiError::Unprocessable(strip(e.to_string())))?;
    if let Some(r) = rows.iter().find(|r| r.plane >= profile.z_nm.len()) {
        return Err(ApiError::Unprocessable(format!(
            "fiducials.csv: plane {} out of range (the profile has {} planes)",
            r.plane,
            profile.z_nm.len()
        )));
    }
    Ok(profile)
}
