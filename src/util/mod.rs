//! Small shared helpers below every stage: FFT helpers, small fixed-size linear algebra, the SIMD switch and
//! fast math kernels, geometry (rectangles, affine maps), atomic file writes and content hashes. Imports
//! nothing else of the crate.

pub(crate) mod fastmath;
pub(crate) mod fft;
pub mod geometry;
pub(crate) mod linalg;
pub mod simd;

use std::io::Write;
use std::path::Path;

/// Write a file atomically: `fill` writes into a buffered temporary file in `path`'s directory, which is then
/// flushed, fsynced, given mode 0644 (Unix) and renamed over `path`. On any error the temporary file is removed
/// and `path` is left as it was.
///
/// # Errors
/// I/O errors of the temporary file, of `fill`, or of the rename.
pub fn write_atomic_with(
    path: &Path,
    fill: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    let mut tmp = tempfile::Builder::new()
        .prefix(".ckm-tmp-")
        .tempfile_in(dir)?;
    {
        let mut w = std::io::BufWriter::new(tmp.as_file_mut());
        fill(&mut w)?;
        w.flush()?;
    }
    tmp.as_file().sync_all()?;
    // tempfile creates 0600; results are meant to be shared like any other output file.
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    tmp.persist(path).map_err(|e| e.error)?;
    sync_dir(dir)
}

/// Flush a directory's entries to disk (after a rename into it, so the new name survives a crash).
/// A no-op where directories cannot be opened for syncing (not Unix).
///
/// # Errors
/// The directory cannot be opened or synced.
pub fn sync_dir(dir: &Path) -> std::io::Result<()> {
    #[cfg(unix)]
    std::fs::File::open(dir)?.sync_all()?;
    #[cfg(not(unix))]
    let _ = dir;
    Ok(())
}

/// Rename `from` to `to` and sync `to`'s directory ([`sync_dir`]).
///
/// # Errors
/// The rename or the sync fails.
pub fn rename_synced(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::rename(from, to)?;
    match to.parent() {
        Some(d) if !d.as_os_str().is_empty() => sync_dir(d),
        _ => sync_dir(Path::new(".")),
    }
}

/// Write `bytes` to `path` atomically ([`write_atomic_with`]); errors name the path.
///
/// # Errors
/// I/O errors, with the path in the message.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    write_atomic_with(path, |w| w.write_all(bytes))
        .map_err(|e| std::io::Error::new(e.kind(), format!("{}: {e}", path.display())))
}

/// SHA-256 of a byte slice, lowercase hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::{Digest, Sha256};
    let d = Sha256::digest(bytes);
    d.iter().map(|b| format!("{b:02x}")).collect()
}

/// SHA-256 of a file's contents, lowercase hex, streamed.
///
/// # Errors
/// I/O errors.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    use sha2::{Digest, Sha256};
    use std::io::Read;
    let mut f = std::fs::File::open(path)?;
    let mut h = Sha256::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// Serde helpers for values that may be NaN: serde_json writes NaN as `null`; these read `null` back as NaN.
pub mod nan_serde {
    use serde::{Deserialize, Deserializer};

    /// `f64` or `null` (→ NaN).
    pub fn f64<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }

    /// `[f64 | null]`.
    pub fn vec_f64<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<f64>, D::Error> {
        Ok(Vec::<Option<f64>>::deserialize(d)?
            .into_iter()
            .map(|v| v.unwrap_or(f64::NAN))
            .collect())
    }

    /// Two arrays of `f64 | null`.
    pub fn vec2_f64<'de, D: Deserializer<'de>>(d: D) -> Result<[Vec<f64>; 2], D::Error> {
        let [a, b] = <[Vec<Option<f64>>; 2]>::deserialize(d)?;
        let f = |v: Vec<Option<f64>>| v.into_iter().map(|x| x.unwrap_or(f64::NAN)).collect();
        Ok([f(a), f(b)])
    }

    /// Two arrays of pairs of `f64 | null`.
    pub fn vec2_pair_f64<'de, D: Deserializer<'de>>(
        d: D,
    ) -> Result<[Vec<(f64, f64)>; 2], D::Error> {
        let [a, b] = <[Vec<(Option<f64>, Option<f64>)>; 2]>::deserialize(d)?;
        let f = |v: Vec<(Option<f64>, Option<f64>)>| {
            v.into_iter()
                .map(|(x, y)| (x.unwrap_or(f64::NAN), y.unwrap_or(f64::NAN)))
                .collect()
        };
        Ok([f(a), f(b)])
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_write_replaces_and_leaves_no_temp() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("a.json");
        write_atomic(&p, b"one").unwrap();
        write_atomic(&p, b"two").unwrap();
        assert_eq!(std::fs::read(&p).unwrap(), b"two");
        let n = std::fs::read_dir(dir.path()).unwrap().count();
        assert_eq!(n, 1);
        assert!(write_atomic(&dir.path().join("missing/x"), b"x").is_err());
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }
}
