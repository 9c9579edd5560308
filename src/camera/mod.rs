//! Camera backends: where a frame comes from once the rig has triggered. Each backend returns
//! the frame's encoded bytes (PNG or TIFF), checked to decode at the configured size and bit
//! depth; the session store writes them atomically.
//!
//! Architecture Invariant: a backend never writes into the session directory; it hands bytes
//! to the capture loop, which alone decides the file name.

pub mod command;
pub mod watch;

use std::path::PathBuf;

/// A captured frame, still encoded as its backend delivered it.
#[derive(Debug, Clone)]
pub struct Frame {
    /// The encoded image file (PNG or TIFF).
    pub bytes: Vec<u8>,
    /// File extension for the session (`png` or `tiff`), from the bytes' signature.
    pub extension: &'static str,
    /// Bits per channel, from decoding.
    pub bit_depth: u8,
}

/// What a frame must look like to be accepted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FrameSpec {
    pub width: u32,
    pub height: u32,
    /// 8 or 16.
    pub bit_depth: u8,
}

/// Why a backend could not deliver a frame.
#[derive(Debug, thiserror::Error)]
pub enum CameraError {
    #[error("camera command {command:?} failed: {why}")]
    Command { command: String, why: String },
    #[error("camera command {command:?} timed out after {seconds} s")]
    Timeout { command: String, seconds: f64 },
    #[error("no frame appeared in {dir} within {seconds} s")]
    WatchTimeout { dir: PathBuf, seconds: f64 },
    #[error(
        "{dir}: {found} image file(s) for one trigger, but camera.exposures_s lists {expected} \
         exposures (the camera's own bracketing must take {expected} shots); moved to {kept}"
    )]
    WrongCount {
        dir: PathBuf,
        found: usize,
        expected: usize,
        /// Where the files went, so that the next trigger starts from an empty directory.
        kept: PathBuf,
    },
    #[error("{source_name}: {why}")]
    BadFrame { source_name: String, why: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
}

impl CameraError {
    /// Whether trying the same capture again may help (a transient failure).
    pub fn is_transient(&self) -> bool {
        matches!(
            self,
            CameraError::Command { .. } | CameraError::Timeout { .. } | CameraError::Io { .. }
        )
    }
}

/// Checks that `bytes` decode as an RGB image of the expected size and bit depth.
/// `source_name` (a file or command) names the frame in errors.
pub fn check_frame(
    bytes: Vec<u8>,
    spec: FrameSpec,
    source_name: &str,
) -> Result<Frame, CameraError> {
    let bad = |why: String| CameraError::BadFrame {
        source_name: source_name.to_string(),
        why,
    };
    let extension = match bytes.get(..4) {
        Some([0x89, b'P', b'N', b'G']) => "png",
        Some([b'I', b'I', 42, 0]) | Some([b'M', b'M', 0, 42]) => "tiff",
        _ => return Err(bad("not a PNG or TIFF file".into())),
    };
    let image =
        image::load_from_memory(&bytes).map_err(|e| bad(format!("does not decode: {e}")))?;
    if (image.width(), image.height()) != (spec.width, spec.height) {
        return Err(bad(format!(
            "is {}x{}, the camera is configured for {}x{}",
            image.width(),
            image.height(),
            spec.width,
            spec.height
        )));
    }
    use image::ColorType as C;
    let bit_depth = match image.color() {
        C::Rgb8 | C::Rgba8 | C::L8 | C::La8 => 8,
        C::Rgb16 | C::Rgba16 | C::L16 | C::La16 => 16,
        other => return Err(bad(format!("colour type {other:?} is not 8- or 16-bit"))),
    };
    if bit_depth != spec.bit_depth {
        return Err(bad(format!(
            "is {bit_depth}-bit, the camera is configured for {}-bit",
            spec.bit_depth
        )));
    }
    Ok(Frame {
        bytes,
        extension,
        bit_depth,
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub fn png(width: u32, height: u32) -> Vec<u8> {
        let img = image::RgbImage::from_fn(width, height, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let mut out = std::io::Cursor::new(Vec::new());
        img.write_to(&mut out, image::ImageFormat::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn accepts_matching_png_and_rejects_wrong_size_depth_and_garbage() {
        let spec = FrameSpec {
            width: 8,
            height: 6,
            bit_depth: 8,
        };
        let frame = check_frame(png(8, 6), spec, "a.png").unwrap();
        assert_eq!((frame.extension, frame.bit_depth), ("png", 8));
        let e = check_frame(png(8, 5), spec, "b.png")
            .unwrap_err()
            .to_string();
        assert!(e.contains("b.png") && e.contains("8x5"), "{e}");
        let e = check_frame(
            png(8, 6),
            FrameSpec {
                bit_depth: 16,
                ..spec
            },
            "c.png",
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("8-bit"), "{e}");
        let mut truncated = png(8, 6);
        truncated.truncate(40);
        let e = check_frame(truncated, spec, "d.png")
            .unwrap_err()
            .to_string();
        assert!(e.contains("d.png") && e.contains("decode"), "{e}");
        assert!(check_frame(b"hello world".to_vec(), spec, "e").is_err());
    }
}
