//! Adapter checkpoints: theta, Adam moments, step and provenance in one checksummed file,
//! written atomically (temporary file, fsync, rename, fsync of the folder).
//!
//! Layout (little-endian):
//! ```text
//! magic "MOSAICAD" | version u32 = 1 | theta_len u32 | step u64
//! | theta f32 x P | adam_m f32 x P | adam_v f32 x P
//! | provenance_len u32 | provenance (UTF-8 JSON) | crc32 (ISO-HDLC) of everything before
//! ```
//! A raw little-endian f32 file of exactly `theta_len` values (as `theta_init.bin` in a bundle)
//! is accepted too, as a theta with zero Adam state.

use std::io::Write;
use std::path::Path;

use crate::Error;

const MAGIC: &[u8; 8] = b"MOSAICAD";
const VERSION: u32 = 1;
const CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);

/// An adapter checkpoint.
#[derive(Debug, Clone, PartialEq)]
pub struct Checkpoint {
    pub theta: Vec<f32>,
    pub adam_m: Vec<f32>,
    pub adam_v: Vec<f32>,
    /// Adam steps taken.
    pub step: u64,
    /// Free-form JSON: bundle, data, rounds, time.
    pub provenance: String,
}

impl Checkpoint {
    /// A fresh checkpoint (zero Adam state) around `theta`.
    pub fn from_theta(theta: Vec<f32>, provenance: impl Into<String>) -> Self {
        let n = theta.len();
        Self { theta, adam_m: vec![0.0; n], adam_v: vec![0.0; n], step: 0, provenance: provenance.into() }
    }

    /// Serialises to bytes.
    pub fn to_bytes(&self) -> Vec<u8> {
        let mut b = Vec::new();
        self.encode_into(&mut b);
        b
    }

    /// Serialised size in bytes.
    pub fn encoded_len(&self) -> usize {
        8 + 4 + 4 + 8 + 12 * self.theta.len() + 4 + self.provenance.len() + 4
    }

    /// Serialises into `b` (cleared first); allocates only when `b`'s capacity is too small.
    pub fn encode_into(&self, b: &mut Vec<u8>) {
        let n = self.theta.len();
        b.clear();
        b.reserve(self.encoded_len());
        b.extend_from_slice(MAGIC);
        b.extend_from_slice(&VERSION.to_le_bytes());
        b.extend_from_slice(&(n as u32).to_le_bytes());
        b.extend_from_slice(&self.step.to_le_bytes());
        for v in self.theta.iter().chain(&self.adam_m).chain(&self.adam_v) {
            b.extend_from_slice(&v.to_le_bytes());
        }
        b.extend_from_slice(&(self.provenance.len() as u32).to_le_bytes());
        b.extend_from_slice(self.provenance.as_bytes());
        let crc = CRC.checksum(b);
        b.extend_from_slice(&crc.to_le_bytes());
    }

    /// Parses bytes; `path` only names the file in errors; `expect_len` checks theta's length.
    pub fn from_bytes(bytes: &[u8], path: &Path, expect_len: Option<usize>) -> Result<Self, Error> {
        let bad = |p: String| Error::file(path, p);
        if bytes.len() < 8 || &bytes[..8] != MAGIC {
            // A raw theta file?
            if bytes.len().is_multiple_of(4) && expect_len.is_some_and(|n| n * 4 == bytes.len()) {
                let theta = bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
                return Ok(Self::from_theta(theta, "{\"source\":\"raw theta file\"}"));
            }
            return Err(bad(format!(
                "not an adapter checkpoint (no MOSAICAD magic) nor a raw theta of {} values ({} bytes)",
                expect_len.map_or("?".into(), |n| n.to_string()),
                bytes.len()
            )));
        }
        if bytes.len() < 8 + 4 + 4 + 8 + 4 + 4 {
            return Err(bad(format!("truncated: {} bytes", bytes.len())));
        }
        let (body, crc_bytes) = bytes.split_at(bytes.len() - 4);
        let want = u32::from_le_bytes([crc_bytes[0], crc_bytes[1], crc_bytes[2], crc_bytes[3]]);
        let got = CRC.checksum(body);
        if want != got {
            return Err(bad(format!(
                "checksum mismatch (stored {want:08x}, computed {got:08x}): truncated or corrupted"
            )));
        }
        let u32_at = |o: usize| u32::from_le_bytes([body[o], body[o + 1], body[o + 2], body[o + 3]]);
        let version = u32_at(8);
        if version != VERSION {
            return Err(bad(format!("checkpoint version {version}, this runtime reads {VERSION}")));
        }
        let n = u32_at(12) as usize;
        if let Some(e) = expect_len {
            if e != n {
                return Err(bad(format!("theta length {n}, the bundle's adapter needs {e}")));
            }
        }
        let mut step_b = [0u8; 8];
        step_b.copy_from_slice(&body[16..24]);
        let step = u64::from_le_bytes(step_b);
        let floats_end = 24 + 12 * n;
        if body.len() < floats_end + 4 {
            return Err(bad(format!("truncated: {} bytes for theta length {n}", bytes.len())));
        }
        let f = |k: usize| -> Vec<f32> {
            body[24 + 4 * n * k..24 + 4 * n * (k + 1)]
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        };
        let plen = u32_at(floats_end) as usize;
        if body.len() != floats_end + 4 + plen {
            return Err(bad("provenance length disagrees with the file size".into()));
        }
        let provenance =
            String::from_utf8(body[floats_end + 4..].to_vec()).map_err(|_| bad("provenance is not UTF-8".into()))?;
        let ck = Self { theta: f(0), adam_m: f(1), adam_v: f(2), step, provenance };
        if ck.theta.iter().any(|v| !v.is_finite()) {
            return Err(bad("theta holds non-finite values".into()));
        }
        Ok(ck)
    }

    /// Loads a checkpoint (or raw theta) file.
    pub fn load(path: &Path, expect_len: Option<usize>) -> Result<Self, Error> {
        let bytes = std::fs::read(path).map_err(|e| Error::file(path, format!("cannot read checkpoint: {e}")))?;
        Self::from_bytes(&bytes, path, expect_len)
    }

    /// Writes atomically: a crash at any point leaves either the old or the new file.
    pub fn save_atomic(&self, path: &Path) -> Result<(), Error> {
        write_atomic(path, &self.to_bytes())
    }
}

/// Writes `bytes` to `path` via a temporary file in the same folder, fsync and rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), Error> {
    write_atomic_via(path, &temp_path_for(path), bytes)
}

/// The temporary file [`write_atomic`] uses for `path` (same folder, per process).
pub fn temp_path_for(path: &Path) -> std::path::PathBuf {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "checkpoint".into());
    dir.join(format!(".{name}.tmp-{}", std::process::id()))
}

/// [`write_atomic`] with a given temporary file (in `path`'s folder); allocation-free on success
/// for paths shorter than the standard library's on-stack path buffer.
pub fn write_atomic_via(path: &Path, tmp: &Path, bytes: &[u8]) -> Result<(), Error> {
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty()).unwrap_or(Path::new("."));
    let io = |what: &str, e: std::io::Error| Error::file(path, format!("{what}: {e}"));
    {
        let mut f = std::fs::File::create(tmp).map_err(|e| io("creating temporary file", e))?;
        f.write_all(bytes).map_err(|e| io("writing", e))?;
        f.sync_all().map_err(|e| io("fsync", e))?;
    }
    std::fs::rename(tmp, path).map_err(|e| io("rename", e))?;
    if let Ok(d) = std::fs::File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_and_every_corruption_is_named() {
        let dir = std::env::temp_dir().join(format!("mosaic-ck-{}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("dir");
        let p = dir.join("a.ckpt");
        let mut ck = Checkpoint::from_theta(vec![0.5, -1.0, 2.0], "{\"x\":1}");
        ck.step = 7;
        ck.adam_m[1] = 0.25;
        ck.save_atomic(&p).expect("save");
        assert_eq!(Checkpoint::load(&p, Some(3)).expect("load"), ck);
        let e = Checkpoint::load(&p, Some(4)).expect_err("length");
        assert!(e.to_string().contains("theta length 3"), "{e}");
        let mut bytes = std::fs::read(&p).expect("read");
        bytes[30] ^= 0x40;
        let e = Checkpoint::from_bytes(&bytes, &p, Some(3)).expect_err("flip");
        assert!(e.to_string().contains("checksum mismatch") && e.to_string().contains("a.ckpt"), "{e}");
        let e = Checkpoint::from_bytes(&bytes[..20], &p, Some(3)).expect_err("truncated");
        assert!(e.to_string().contains("truncated"), "{e}");
        let raw: Vec<u8> = [1.0f32, 2.0, 3.0].iter().flat_map(|v| v.to_le_bytes()).collect();
        assert_eq!(Checkpoint::from_bytes(&raw, &p, Some(3)).expect("raw").theta, vec![1.0, 2.0, 3.0]);
        assert!(Checkpoint::from_bytes(&raw, &p, Some(4)).is_err());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
