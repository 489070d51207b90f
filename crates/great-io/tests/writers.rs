//! Disparity writers: exact byte layouts, round trips, the KITTI rounding rule, extension
//! dispatch, and atomic writes that leave nothing behind on failure.

mod common;
use common::{listing, scratch};
use great_io::*;
use great_tensor::Tensor;

fn map(h: usize, w: usize, data: &[f32]) -> Tensor {
    Tensor::new(&[h, w], data.to_vec()).unwrap()
}

/// The Middlebury layout, byte for byte, on a 2 x 3 map: header `Pf\n3 2\n-1\n`, then the
/// bottom row first, f32 little-endian.
#[test]
fn pfm_bytes_of_a_2x3_map() {
    let dir = scratch("pfm_bytes");
    let p = dir.join("d.pfm");
    // Top row 1, 2, 3; bottom row 4, 5, -1.5.
    write_pfm(&p, &map(2, 3, &[1.0, 2.0, 3.0, 4.0, 5.0, -1.5])).unwrap();
    let mut want = b"Pf\n3 2\n-1\n".to_vec();
    #[rustfmt::skip]
    want.extend_from_slice(&[
        0x00, 0x00, 0x80, 0x40, // 4.0   (bottom row first)
        0x00, 0x00, 0xa0, 0x40, // 5.0
        0x00, 0x00, 0xc0, 0xbf, // -1.5
        0x00, 0x00, 0x80, 0x3f, // 1.0   (then the top row)
        0x00, 0x00, 0x00, 0x40, // 2.0
        0x00, 0x00, 0x40, 0x40, // 3.0
    ]);
    assert_eq!(std::fs::read(&p).unwrap(), want);
    assert_eq!(listing(&dir), ["d.pfm"], "no temporary left behind");
}

#[test]
fn pfm_round_trip_keeps_every_bit() {
    let dir = scratch("pfm_round");
    let data: Vec<f32> = (0..35)
        .map(|i| match i {
            0 => f32::INFINITY,
            1 => f32::NEG_INFINITY,
            2 => -0.0,
            3 => f32::MIN_POSITIVE,
            _ => (i as f32 * 0.731).sin() * 100.0,
        })
        .collect();
    // [1, 1, H, W] is accepted and written as one map.
    let t = Tensor::new(&[1, 1, 5, 7], data.clone()).unwrap();
    write_pfm(dir.join("r.pfm"), &t).unwrap();
    let back = read_pfm(dir.join("r.pfm")).unwrap();
    assert_eq!(back.shape(), &[5, 7]);
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    assert_eq!(bits(back.data()), bits(&data));
    // NaN survives too.
    write_pfm(dir.join("n.pfm"), &map(1, 2, &[f32::NAN, 1.0])).unwrap();
    assert!(read_pfm(dir.join("n.pfm")).unwrap().data()[0].is_nan());
}

#[test]
fn read_pfm_accepts_big_endian_colour_and_loose_headers() {
    let dir = scratch("pfm_read");
    // Big-endian (positive scale), colour, header split over odd whitespace; 2 x 1 pixels.
    let mut b = b"PF\n2\n1 \n1.0\n".to_vec();
    for v in [1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0] {
        b.extend_from_slice(&v.to_be_bytes());
    }
    std::fs::write(dir.join("c.pfm"), &b).unwrap();
    let t = read_pfm(dir.join("c.pfm")).unwrap();
    assert_eq!(t.shape(), &[3, 1, 2]);
    assert_eq!(t.data(), &[1.0, 4.0, 2.0, 5.0, 3.0, 6.0]);

    for (name, bytes) in [
        ("short.pfm", b"Pf\n2 2\n-1\n\0\0\0\0".to_vec()),
        ("magic.pfm", b"P7\n1 1\n-1\n\0\0\0\0".to_vec()),
        ("scale.pfm", b"Pf\n1 1\n0\n\0\0\0\0".to_vec()),
        ("width.pfm", b"Pf\nx 1\n-1\n\0\0\0\0".to_vec()),
        (
            "huge.pfm",
            b"Pf\n99999999999 99999999999\n-1\n\0\0\0\0".to_vec(),
        ),
        ("empty.pfm", Vec::new()),
    ] {
        std::fs::write(dir.join(name), &bytes).unwrap();
        let e = read_pfm(dir.join(name)).unwrap_err();
        assert!(matches!(e, IoError::Malformed { .. }), "{name}: {e}");
        assert!(e.to_string().contains(name), "{e}");
    }
    assert!(matches!(
        read_pfm(dir.join("nothing.pfm")),
        Err(IoError::NotFound { .. })
    ));
}

#[test]
fn kitti_rounding_rule() {
    let cases: [(f32, u16); 14] = [
        (0.0, 0),
        (1.0, 256),
        (1.0 / 512.0, 1),  // exactly half a step rounds up (half away from zero)
        (1.0 / 1024.0, 0), // below half a step: 0, i.e. invalid
        (0.5 + 1.0 / 512.0, 129),
        (10.25, 2624),
        (191.75, 49088),
        (65535.0 / 256.0, 65535), // the largest encodable disparity
        (300.0, 65535),           // clamped
        (-0.001, 0),              // negative: invalid
        (-5.0, 0),
        (f32::NAN, 0),
        (f32::INFINITY, 0),
        (f32::NEG_INFINITY, 0),
    ];
    for (d, want) in cases {
        assert_eq!(kitti_u16(d), want, "disparity {d}");
    }
}

#[test]
fn kitti_png_round_trip() {
    let dir = scratch("kitti");
    let p = dir.join("d.png");
    let data = [0.0, 1.0, 10.25, -3.0, f32::NAN, 300.0];
    write_disparity(&p, &map(2, 3, &data)).unwrap();
    let img = image::open(&p).unwrap();
    let g = match img {
        image::DynamicImage::ImageLuma16(g) => g,
        other => panic!("expected 16-bit grayscale, got {:?}", other.color()),
    };
    assert_eq!(g.dimensions(), (3, 2));
    assert_eq!(g.as_raw(), &[0, 256, 2624, 0, 0, 65535]);
}

#[test]
fn exr_round_trip() {
    use exr::prelude::*;
    let dir = scratch("exr");
    let p = dir.join("d.exr");
    let data: Vec<f32> = (0..12).map(|i| i as f32 * 1.5 - 3.0).collect();
    write_disparity(&p, &Tensor::new(&[1, 3, 4], data.clone()).unwrap()).unwrap();
    let img = read()
        .no_deep_data()
        .largest_resolution_level()
        .all_channels()
        .first_valid_layer()
        .all_attributes()
        .from_file(&p)
        .unwrap();
    let layer = &img.layer_data;
    assert_eq!(layer.size, Vec2(4, 3));
    assert_eq!(layer.channel_data.list.len(), 1, "single channel");
    let ch = &layer.channel_data.list[0];
    assert_eq!(ch.name, Text::from("Y"));
    match &ch.sample_data {
        FlatSamples::F32(v) => assert_eq!(v, &data),
        other => panic!("expected f32 samples, got {other:?}"),
    }
}

/// npy v1.0: magic, version 1.0, header length, dict, space padding to 64 bytes, '\n'.
#[test]
fn npy_layout() {
    let dir = scratch("npy");
    let p = dir.join("d.npy");
    write_disparity(&p, &map(2, 3, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])).unwrap();
    let b = std::fs::read(&p).unwrap();
    assert_eq!(&b[..8], b"\x93NUMPY\x01\x00");
    let hl = u16::from_le_bytes([b[8], b[9]]) as usize;
    assert_eq!((10 + hl) % 64, 0, "data aligned to 64 bytes");
    let header = std::str::from_utf8(&b[10..10 + hl]).unwrap();
    assert_eq!(
        header.trim_end(),
        "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }"
    );
    assert!(header.ends_with('\n'));
    let vals: Vec<f32> = b[10 + hl..]
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert_eq!(vals, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
    // These 152 bytes were checked once to be identical to numpy's `np.save` of the same array.
    assert_eq!(b.len(), 152);
    // A header that just fits before the next 64-byte boundary, and one that does not.
    for (h, w) in [(1, 1), (123456, 7890), (1234567890, 1234567890)] {
        let e = encode_npy(h, w, &[]);
        let hl = u16::from_le_bytes([e[8], e[9]]) as usize;
        assert_eq!((10 + hl) % 64, 0);
        assert_eq!(e.len(), 10 + hl);
        assert_eq!(e[e.len() - 1], b'\n');
    }
}

#[test]
fn extension_selects_the_writer() {
    assert_eq!(
        DisparityFormat::from_path("a/B.PFM".as_ref()).unwrap(),
        DisparityFormat::Pfm
    );
    assert_eq!(
        DisparityFormat::from_path("x.Png".as_ref()).unwrap(),
        DisparityFormat::KittiPng
    );
    let dir = scratch("ext");
    let t = map(1, 1, &[1.0]);
    for name in ["d.jpg", "d", "d.pfm.tmp"] {
        let e = write_disparity(dir.join(name), &t).unwrap_err();
        assert!(matches!(e, IoError::UnsupportedExtension { .. }), "{e}");
        assert!(e.to_string().contains(name), "{e}");
    }
    assert!(
        listing(&dir).is_empty(),
        "nothing written: {:?}",
        listing(&dir)
    );
}

#[test]
fn bad_shapes_are_errors_and_write_nothing() {
    let dir = scratch("shapes");
    for (name, t) in [
        ("two.pfm", Tensor::zeros(&[2, 3, 4])),
        ("vec.npy", Tensor::zeros(&[5])),
        ("empty.exr", Tensor::zeros(&[0, 4])),
        ("batch.png", Tensor::zeros(&[2, 1, 3, 3])),
    ] {
        let e = write_disparity(dir.join(name), &t).unwrap_err();
        assert!(matches!(e, IoError::Shape { .. }), "{name}: {e}");
        assert!(e.to_string().contains(name));
    }
    assert!(write_colormap_png(
        dir.join("c.png"),
        &Tensor::zeros(&[3]),
        ColorMap::Turbo,
        None
    )
    .is_err());
    assert!(listing(&dir).is_empty(), "{:?}", listing(&dir));
}

/// A write whose final rename fails (the target is an existing directory) reports the path
/// and leaves neither an output nor a temporary; so does a target in a missing directory.
#[test]
fn failed_writes_leave_nothing_behind() {
    let dir = scratch("atomic");
    let t = map(2, 2, &[1.0, 2.0, 3.0, 4.0]);
    for name in ["out.pfm", "out.png", "out.exr", "out.npy"] {
        let target = dir.join(name);
        std::fs::create_dir(&target).unwrap();
        let e = write_disparity(&target, &t).unwrap_err();
        assert!(matches!(e, IoError::Write { .. }), "{name}: {e}");
        assert!(e.to_string().contains(name), "{e}");
        assert!(target.is_dir(), "the directory is untouched");
        std::fs::remove_dir(&target).unwrap();
    }
    let e = write_colormap_png(dir.join("prev.png"), &t, ColorMap::Turbo, None);
    assert!(e.is_ok());
    std::fs::remove_file(dir.join("prev.png")).unwrap();
    assert!(listing(&dir).is_empty(), "stray files: {:?}", listing(&dir));

    let missing = dir.join("no/such/dir/out.pfm");
    let e = write_pfm(&missing, &t).unwrap_err();
    assert!(matches!(e, IoError::Write { .. }), "{e}");
    assert!(e.to_string().contains("out.pfm"));
    assert!(listing(&dir).is_empty());
}

/// Writing over an existing output replaces it whole.
#[test]
fn overwrite_replaces_the_file() {
    let dir = scratch("overwrite");
    let p = dir.join("d.pfm");
    std::fs::write(&p, vec![b'x'; 10_000]).unwrap();
    write_pfm(&p, &map(1, 2, &[7.0, 8.0])).unwrap();
    assert_eq!(read_pfm(&p).unwrap().data(), &[7.0, 8.0]);
    assert_eq!(listing(&dir), ["d.pfm"]);
}

#[test]
fn colormap_preview() {
    let dir = scratch("colormap");
    let p = dir.join("c.png");
    // The automatic range covers every finite value, negative ones too (synth-v1 maps are
    // mostly negative and used to come out black); non-finite values are black.
    let data = [-3.0, 1.0, 2.0, 3.0, f32::NAN, 5.0, f32::INFINITY, -1.0];
    write_colormap_png(&p, &map(2, 4, &data), ColorMap::Cubehelix, None).unwrap();
    let img = image::open(&p).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (4, 2));
    assert_eq!(img.get_pixel(0, 0).0, cubehelix(0.0), "the minimum, -3");
    assert_eq!(img.get_pixel(1, 1).0, cubehelix(1.0), "the maximum, 5");
    assert_eq!(img.get_pixel(1, 0).0, cubehelix(0.5), "1 is mid-range");
    assert_eq!(img.get_pixel(3, 1).0, cubehelix(0.25), "-1");
    assert_eq!(img.get_pixel(0, 1).0, INVALID_RGB, "NaN is marked");
    assert_eq!(img.get_pixel(2, 1).0, INVALID_RGB, "inf is marked");
    assert_eq!(finite_range(&map(1, 2, &[f32::NAN, f32::NAN])), None);
    assert_eq!(INVALID_RGB, [0, 0, 0], "invalid pixels are black");
    assert_eq!(cubehelix(0.0), [0, 0, 0]);
    assert_eq!(cubehelix(1.0), [255, 255, 255]);
    // Brightness (Rec. 601 luma) rises monotonically along the ramp.
    let luma = |c: [u8; 3]| 0.299 * c[0] as f32 + 0.587 * c[1] as f32 + 0.114 * c[2] as f32;
    let mut prev = -1.0;
    for i in 0..=64 {
        let l = luma(cubehelix(i as f32 / 64.0));
        assert!(l >= prev - 1.0, "luma falls at {i}: {l} < {prev}");
        prev = l;
    }
    // A fixed range, and a constant map.
    write_colormap_png(&p, &map(1, 2, &[4.0, 4.0]), ColorMap::Cubehelix, None).unwrap();
    write_colormap_png(
        &p,
        &map(1, 2, &[0.5, 9.0]),
        ColorMap::Cubehelix,
        Some((0.0, 1.0)),
    )
    .unwrap();
    let img = image::open(&p).unwrap().to_rgb8();
    assert_eq!(img.get_pixel(1, 0).0, cubehelix(1.0), "clamped to the top");
    assert_eq!(listing(&dir), ["c.png"]);
}

/// Every map's ends and known points; the range is clamped; NaN in is the low end.
#[test]
fn colour_maps() {
    assert_eq!(ColorMap::Gray.color(0.0), [0, 0, 0]);
    assert_eq!(ColorMap::Gray.color(1.0), [255, 255, 255]);
    assert_eq!(ColorMap::Gray.color(0.5), [128, 128, 128]);
    assert_eq!(ColorMap::Jet.color(0.0), [0, 0, 128]);
    assert_eq!(ColorMap::Jet.color(0.5), [128, 255, 128]);
    assert_eq!(ColorMap::Jet.color(1.0), [128, 0, 0]);
    assert_eq!(ColorMap::Turbo.color(0.0), [48, 18, 59]);
    assert_eq!(ColorMap::Turbo.color(1.0), [122, 4, 3]);
    assert_eq!(ColorMap::Turbo.color(0.5), [164, 252, 60]);
    assert_eq!(ColorMap::Magma.color(0.0), [0, 0, 4]);
    assert_eq!(ColorMap::Magma.color(1.0), [252, 253, 191]);
    assert_eq!(ColorMap::Cubehelix.color(0.3), cubehelix(0.3));
    for m in ColorMap::NAMES {
        let m = ColorMap::from_name(m).unwrap();
        assert_eq!(m.color(-1.0), m.color(0.0));
        assert_eq!(m.color(2.0), m.color(1.0));
        assert_eq!(m.color(f32::NAN), m.color(0.0));
    }
    assert_eq!(ColorMap::from_name("GREY"), Some(ColorMap::Gray));
    assert_eq!(ColorMap::from_name("viridis"), None);
    // Magma's brightness rises along the map (it is perceptually ordered).
    let luma = |c: [u8; 3]| 0.299 * c[0] as f32 + 0.587 * c[1] as f32 + 0.114 * c[2] as f32;
    for i in 0..64 {
        let (a, b) = (
            ColorMap::Magma.color(i as f32 / 64.0),
            ColorMap::Magma.color((i + 1) as f32 / 64.0),
        );
        assert!(luma(b) >= luma(a) - 0.5, "magma luma falls at {i}/64");
    }
    // A preview: turbo, fixed range, NaN black.
    let dir = scratch("colour_maps");
    let p = dir.join("t.png");
    write_colormap_png(
        &p,
        &map(1, 3, &[0.0, 10.0, f32::NAN]),
        ColorMap::Turbo,
        Some((0.0, 10.0)),
    )
    .unwrap();
    let img = image::open(&p).unwrap().to_rgb8();
    assert_eq!(img.get_pixel(0, 0).0, [48, 18, 59]);
    assert_eq!(img.get_pixel(1, 0).0, [122, 4, 3]);
    assert_eq!(img.get_pixel(2, 0).0, [0, 0, 0]);
}
