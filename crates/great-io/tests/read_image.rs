//! read_image: formats, the grayscale / alpha / 16-bit rules, and errors that name the file.

mod common;
use common::scratch;
use great_io::{read_image, IoError};
use image::{ImageBuffer, Luma, LumaA, Rgb, Rgba};

/// Pixel (c, y, x) of a [1, 3, H, W] tensor.
fn px(t: &great_tensor::Tensor, c: usize, y: usize, x: usize) -> f32 {
    let (h, w) = (t.shape()[2], t.shape()[3]);
    t.data()[(c * h + y) * w + x]
}

#[test]
fn rgb8_png_is_planar_rgb_0_to_255() {
    let dir = scratch("rgb8");
    let p = dir.join("a.png");
    // 3 x 2, every sample distinct, including 0 and 255.
    let img = ImageBuffer::from_fn(3, 2, |x, y| {
        let i = (y * 3 + x) as u8;
        Rgb([i * 40, 255 - i, if i == 0 { 0 } else { 255 }])
    });
    img.save(&p).unwrap();
    let t = read_image(&p).unwrap();
    assert_eq!(t.shape(), &[1, 3, 2, 3]);
    for y in 0..2 {
        for x in 0..3 {
            let i = (y * 3 + x) as f32;
            assert_eq!(px(&t, 0, y, x), i * 40.0);
            assert_eq!(px(&t, 1, y, x), 255.0 - i);
            assert_eq!(px(&t, 2, y, x), if i == 0.0 { 0.0 } else { 255.0 });
        }
    }
}

#[test]
fn alpha_is_dropped_and_gray_is_replicated() {
    let dir = scratch("alpha_gray");
    let rgba = ImageBuffer::from_fn(2, 2, |x, y| Rgba([10 + x as u8, 20 + y as u8, 30, 7]));
    rgba.save(dir.join("rgba.png")).unwrap();
    let t = read_image(dir.join("rgba.png")).unwrap();
    assert_eq!(t.shape(), &[1, 3, 2, 2]);
    assert_eq!(
        (px(&t, 0, 1, 1), px(&t, 1, 1, 1), px(&t, 2, 1, 1)),
        (11.0, 21.0, 30.0)
    );

    let gray = ImageBuffer::from_fn(3, 1, |x, _| Luma([[0u8, 128, 255][x as usize]]));
    gray.save(dir.join("gray.png")).unwrap();
    let la = ImageBuffer::from_fn(3, 1, |x, _| LumaA([[0u8, 128, 255][x as usize], 99]));
    la.save(dir.join("gray_alpha.png")).unwrap();
    for name in ["gray.png", "gray_alpha.png"] {
        let t = read_image(dir.join(name)).unwrap();
        assert_eq!(t.shape(), &[1, 3, 1, 3], "{name}");
        for c in 0..3 {
            let row: Vec<f32> = (0..3).map(|x| px(&t, c, 0, x)).collect();
            assert_eq!(row, [0.0, 128.0, 255.0], "{name} channel {c}");
        }
    }
}

/// The 16-bit rule: every sample becomes `value >> 8` (Pillow's rule for 16-bit colour PNGs),
/// for RGB, RGBA, gray and gray + alpha alike.
#[test]
fn sixteen_bit_keeps_the_high_byte() {
    let dir = scratch("sixteen");
    let vals: [u16; 8] = [
        0x0000, 0x00ff, 0x0100, 0x7f80, 0x80ff, 0xfeff, 0xff00, 0xffff,
    ];
    let expect: Vec<f32> = vals.iter().map(|v| (v >> 8) as f32).collect();
    assert_eq!(expect, [0.0, 0.0, 1.0, 127.0, 128.0, 254.0, 255.0, 255.0]);
    let v = |x: u32, y: u32| vals[(y * 4 + x) as usize];

    ImageBuffer::from_fn(4, 2, |x, y| Luma([v(x, y)]))
        .save(dir.join("g16.png"))
        .unwrap();
    ImageBuffer::from_fn(4, 2, |x, y| LumaA([v(x, y), 0x1234]))
        .save(dir.join("ga16.png"))
        .unwrap();
    ImageBuffer::from_fn(4, 2, |x, y| Rgb([v(x, y), v(3 - x, 1 - y), 0x8000]))
        .save(dir.join("rgb16.png"))
        .unwrap();
    ImageBuffer::from_fn(4, 2, |x, y| {
        Rgba([v(x, y), v(3 - x, 1 - y), 0x8000, 0x00ff])
    })
    .save(dir.join("rgba16.png"))
    .unwrap();
    ImageBuffer::from_fn(4, 2, |x, y| Rgb([v(x, y), v(3 - x, 1 - y), 0x8000]))
        .save(dir.join("rgb16.tiff"))
        .unwrap();

    for name in ["g16.png", "ga16.png"] {
        let t = read_image(dir.join(name)).unwrap();
        for c in 0..3 {
            assert_eq!(
                &t.data()[c * 8..(c + 1) * 8],
                &expect[..],
                "{name} channel {c}"
            );
        }
    }
    for name in ["rgb16.png", "rgba16.png", "rgb16.tiff"] {
        let t = read_image(dir.join(name)).unwrap();
        assert_eq!(&t.data()[..8], &expect[..], "{name} R");
        let g: Vec<f32> = expect.iter().rev().copied().collect();
        assert_eq!(&t.data()[8..16], &g[..], "{name} G");
        assert!(t.data()[16..].iter().all(|&b| b == 128.0), "{name} B");
    }
}

#[test]
fn ppm_pgm_and_jpeg_are_read() {
    let dir = scratch("formats");
    // Binary PPM (P6) and PGM (P5) written by hand, 2 x 1.
    let mut ppm = b"P6\n2 1\n255\n".to_vec();
    ppm.extend_from_slice(&[1, 2, 3, 250, 251, 252]);
    std::fs::write(dir.join("a.ppm"), &ppm).unwrap();
    let t = read_image(dir.join("a.ppm")).unwrap();
    assert_eq!(t.data(), &[1.0, 250.0, 2.0, 251.0, 3.0, 252.0]);
    let mut pgm = b"P5\n2 1\n255\n".to_vec();
    pgm.extend_from_slice(&[9, 200]);
    std::fs::write(dir.join("a.pgm"), &pgm).unwrap();
    let t = read_image(dir.join("a.pgm")).unwrap();
    assert_eq!(t.data(), &[9.0, 200.0, 9.0, 200.0, 9.0, 200.0]);
    // JPEG is lossy: a flat colour comes back within a few levels.
    let flat = ImageBuffer::from_pixel(16, 8, Rgb([200u8, 100, 50]));
    flat.save(dir.join("a.jpg")).unwrap();
    let t = read_image(dir.join("a.jpg")).unwrap();
    assert_eq!(t.shape(), &[1, 3, 8, 16]);
    for (c, want) in [200.0f32, 100.0, 50.0].into_iter().enumerate() {
        let plane = &t.data()[c * 128..(c + 1) * 128];
        assert!(
            plane.iter().all(|&v| (v - want).abs() <= 4.0),
            "channel {c}"
        );
    }
    // The format comes from the content: a PNG named .jpg still reads.
    ImageBuffer::from_pixel(2, 2, Rgb([5u8, 6, 7]))
        .save_with_format(dir.join("png_named.jpg"), image::ImageFormat::Png)
        .unwrap();
    assert_eq!(
        read_image(dir.join("png_named.jpg")).unwrap().data()[0],
        5.0
    );
}

#[test]
fn errors_name_the_file_and_do_not_panic() {
    let dir = scratch("errors");
    let missing = dir.join("missing.png");
    let e = read_image(&missing).unwrap_err();
    assert!(matches!(e, IoError::NotFound { .. }), "{e}");
    assert!(e.to_string().contains("missing.png"), "{e}");

    // A directory is not readable as a file.
    let e = read_image(&dir).unwrap_err();
    assert!(matches!(e, IoError::Read { .. }), "{e}");
    assert_eq!(e.path(), dir.as_path());

    let text = dir.join("notes.png");
    std::fs::write(&text, "this is not an image\n").unwrap();
    let e = read_image(&text).unwrap_err();
    assert!(matches!(e, IoError::NotAnImage { .. }), "{e}");
    assert!(e.to_string().contains("notes.png"), "{e}");

    let empty = dir.join("empty.png");
    std::fs::write(&empty, b"").unwrap();
    assert!(matches!(
        read_image(&empty),
        Err(IoError::NotAnImage { .. })
    ));

    // A PNG cut off after its header: recognised, then fails to decode.
    let good = dir.join("good.png");
    ImageBuffer::from_fn(32, 32, |x, y| Rgb([x as u8, y as u8, 7u8]))
        .save(&good)
        .unwrap();
    let bytes = std::fs::read(&good).unwrap();
    let cut = dir.join("cut.png");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let e = read_image(&cut).unwrap_err();
    assert!(matches!(e, IoError::Decode { .. }), "{e}");
    assert!(e.to_string().contains("cut.png"), "{e}");

    // Corrupt bytes inside the PNG data.
    let mut bad = bytes.clone();
    let n = bad.len();
    for b in &mut bad[60..n - 20] {
        *b ^= 0x5a;
    }
    let corrupt = dir.join("corrupt.png");
    std::fs::write(&corrupt, &bad).unwrap();
    assert!(read_image(&corrupt).is_err());

    // A format recognised by its magic bytes but not compiled in.
    let gif = dir.join("a.gif");
    std::fs::write(&gif, b"GIF89a\x01\x00\x01\x00\x00\x00\x00;").unwrap();
    let e = read_image(&gif).unwrap_err();
    assert!(e.to_string().contains("a.gif"), "{e}");
}
