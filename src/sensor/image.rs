use image::RgbImage;
use serde::{Deserialize, Serialize};
use std::io::Cursor;

/// Encoded formats a robot may send. Images travel as the robot's own bytes
/// and are decoded only on the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    Jpeg,
    Png,
}

/// Bounds on what a decoder may allocate, so a hostile image cannot exhaust memory.
#[derive(Debug, Clone, Copy)]
pub struct ImageLimits {
    /// Largest encoded size accepted, bytes.
    pub max_bytes: usize,
    pub max_width: u32,
    pub max_height: u32,
}

impl Default for ImageLimits {
    fn default() -> Self {
        Self {
            max_bytes: 8 * 1024 * 1024,
            max_width: 4096,
            max_height: 4096,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ImageDecodeError {
    #[error("image is empty")]
    Empty,
    #[error("image is {size} bytes, more than the {limit} allowed")]
    TooLarge { size: usize, limit: usize },
    #[error("image is neither JPEG nor PNG")]
    UnknownFormat,
    #[error("image is declared as {declared:?} but its bytes are {actual:?}")]
    FormatMismatch {
        declared: ImageFormat,
        actual: ImageFormat,
    },
    #[error("cannot decode image: {0}")]
    Decode(String),
}

fn sniff(bytes: &[u8]) -> Option<ImageFormat> {
    if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        Some(ImageFormat::Jpeg)
    } else if bytes.starts_with(&[0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A]) {
        Some(ImageFormat::Png)
    } else {
        None
    }
}

/// Decodes a JPEG or PNG into 8-bit RGB, enforcing `limits` before and during decoding.
/// `declared`, when given, must match the bytes' own signature.
pub fn decode_image(
    bytes: &[u8],
    declared: Option<ImageFormat>,
    limits: &ImageLimits,
) -> Result<RgbImage, ImageDecodeError> {
    if bytes.is_empty() {
        return Err(ImageDecodeError::Empty);
    }
    if bytes.len() > limits.max_bytes {
        return Err(ImageDecodeError::TooLarge {
            size: bytes.len(),
            limit: limits.max_bytes,
        });
    }
    let actual = sniff(bytes).ok_or(ImageDecodeError::UnknownFormat)?;
    if let Some(declared) = declared {
        if declared != actual {
            return Err(ImageDecodeError::FormatMismatch { declared, actual });
        }
    }
    let format = match actual {
        ImageFormat::Jpeg => image::ImageFormat::Jpeg,
        ImageFormat::Png => image::ImageFormat::Png,
    };
    let mut reader = image::ImageReader::with_format(Cursor::new(bytes), format);
    let mut l = image::Limits::default();
    l.max_image_width = Some(limits.max_width);
    l.max_image_height = Some(limits.max_height);
    l.max_alloc = Some(limits.max_width as u64 * limits.max_height as u64 * 4);
    reader.limits(l);
    let img = reader
        .decode()
        .map_err(|e| ImageDecodeError::Decode(e.to_string()))?;
    Ok(img.into_rgb8())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn png_bytes(w: u32, h: u32) -> Vec<u8> {
        let img = RgbImage::from_pixel(w, h, image::Rgb([10, 20, 30]));
        let mut out = Vec::new();
        image::DynamicImage::ImageRgb8(img)
            .write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png)
            .expect("encode png");
        out
    }

    #[test]
    fn decodes_png_and_checks_format() {
        let b = png_bytes(8, 4);
        let img = decode_image(&b, Some(ImageFormat::Png), &ImageLimits::default()).unwrap();
        assert_eq!(img.dimensions(), (8, 4));
        assert_eq!(img.get_pixel(3, 2).0, [10, 20, 30]);
        assert!(matches!(
            decode_image(&b, Some(ImageFormat::Jpeg), &ImageLimits::default()),
            Err(ImageDecodeError::FormatMismatch { .. })
        ));
    }

    #[test]
    fn rejects_garbage_truncation_and_oversize() {
        let l = ImageLimits::default();
        assert!(matches!(
            decode_image(&[], None, &l),
            Err(ImageDecodeError::Empty)
        ));
        assert!(matches!(
            decode_image(b"hello world", None, &l),
            Err(ImageDecodeError::UnknownFormat)
        ));
        let b = png_bytes(16, 16);
        assert!(matches!(
            decode_image(&b[..b.len() / 2], None, &l),
            Err(ImageDecodeError::Decode(_))
        ));
        let small = ImageLimits { max_width: 8, ..l };
        assert!(decode_image(&b, None, &small).is_err());
        let tiny = ImageLimits { max_bytes: 10, ..l };
        assert!(matches!(
            decode_image(&b, None, &tiny),
            Err(ImageDecodeError::TooLarge { .. })
        ));
    }
}
