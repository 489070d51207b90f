//! The starting inputs of each target: the committed fixtures and small files made here.

use std::io::{Cursor, Read};
use std::sync::OnceLock;

use crate::{testdata, Target};

/// The seeds of `target`.
pub fn seeds(target: Target) -> Vec<Vec<u8>> {
    match target {
        Target::Safetensors => safetensors_seeds(),
        Target::Pth => pth_files().into_iter().map(|(_, b)| b).collect(),
        Target::Pickle => pickle_seeds(),
        Target::Pfm => pfm_seeds(),
        Target::Image => image_seeds(),
        Target::KeyList => keylist_seeds(),
    }
}

fn pth_files() -> Vec<(String, Vec<u8>)> {
    let dir = testdata().join("pth");
    let mut out: Vec<(String, Vec<u8>)> = std::fs::read_dir(&dir)
        .map(|it| {
            it.filter_map(|e| e.ok())
                .map(|e| e.path())
                .filter(|p| p.extension().is_some_and(|x| x == "pth"))
                .filter_map(|p| {
                    Some((
                        p.file_name()?.to_string_lossy().into_owned(),
                        std::fs::read(&p).ok()?,
                    ))
                })
                .collect()
        })
        .unwrap_or_default();
    out.sort();
    out
}

fn safetensors_seeds() -> Vec<Vec<u8>> {
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;
    let f32s: Vec<u8> = [1.0f32, -2.0, 0.5, 3.0, 0.0, -0.0]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let f16s: Vec<u8> = [0x3c00u16, 0xc000, 0x0001, 0x7bff]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let bf16s: Vec<u8> = [0x3f80u16, 0xbf80]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let f64s: Vec<u8> = 0.25f64.to_le_bytes().to_vec();
    let i64s = vec![0u8; 8];
    let views = vec![
        (
            "module.a.weight",
            TensorView::new(Dtype::F32, vec![2, 3], &f32s).ok(),
        ),
        (
            "module.a.half",
            TensorView::new(Dtype::F16, vec![4], &f16s).ok(),
        ),
        (
            "module.a.bf",
            TensorView::new(Dtype::BF16, vec![2, 1], &bf16s).ok(),
        ),
        (
            "module.a.double",
            TensorView::new(Dtype::F64, vec![], &f64s).ok(),
        ),
        (
            "module.bn.num_batches_tracked",
            TensorView::new(Dtype::I64, vec![], &i64s).ok(),
        ),
    ];
    let views: Vec<(&str, TensorView)> = views
        .into_iter()
        .filter_map(|(k, v)| Some((k, v?)))
        .collect();
    let meta = std::collections::HashMap::from([("format".to_string(), "pt".to_string())]);
    let mut out = Vec::new();
    if let Ok(b) = safetensors::serialize(views.clone(), &Some(meta)) {
        out.push(b);
    }
    if let Ok(b) = safetensors::serialize(views.into_iter().take(1), &None) {
        out.push(b);
    }
    if let Ok(b) = safetensors::serialize(Vec::<(&str, TensorView)>::new(), &None) {
        out.push(b);
    }
    // a synth-v1 file of the small tensors of the GREAT-IGEV list
    if let Ok(text) = std::fs::read_to_string(testdata().join("keys/great_igev.txt")) {
        if let Ok(keys) = great_weights::synth::parse_key_list(&text) {
            let small: Vec<_> = keys
                .into_iter()
                .filter(|(_, s, _)| s.iter().product::<usize>() <= 96)
                .take(40)
                .collect();
            if let Ok(b) = great_weights::synth_file_bytes(&small, 0, "module.") {
                out.push(b);
            }
        }
    }
    out
}

/// The storages of one archive: (key, bytes).
type Storages = Vec<(String, Vec<u8>)>;

/// Storage sets of the valid fixtures, for the pickle target's archives.
fn storage_sets() -> &'static Vec<Storages> {
    static SETS: OnceLock<Vec<Storages>> = OnceLock::new();
    SETS.get_or_init(|| pickle_parts().into_iter().map(|(_, s)| s).collect())
}

/// (data.pkl, storages) of every fixture the reader accepts.
fn pickle_parts() -> Vec<(Vec<u8>, Storages)> {
    let mut out = Vec::new();
    for (_, bytes) in pth_files() {
        if great_weights::read_pth(&bytes).is_err() {
            continue;
        }
        let Ok(mut zip) = zip::ZipArchive::new(Cursor::new(&bytes)) else {
            continue;
        };
        let mut pkl = None;
        let mut storages = Vec::new();
        for i in 0..zip.len() {
            let Ok(mut f) = zip.by_index(i) else { continue };
            let name = f.name().to_string();
            let mut data = Vec::new();
            if f.read_to_end(&mut data).is_err() {
                continue;
            }
            if name.ends_with("/data.pkl") {
                pkl = Some(data);
            } else if let Some((_, key)) = name.split_once("/data/") {
                storages.push((key.to_string(), data));
            }
        }
        if let Some(p) = pkl {
            out.push((p, storages));
        }
    }
    out
}

/// Pickle corpus entries: one byte choosing the storage set, then the pickle.
fn pickle_seeds() -> Vec<Vec<u8>> {
    pickle_parts()
        .into_iter()
        .enumerate()
        .map(|(i, (p, _))| {
            let mut v = vec![i as u8];
            v.extend_from_slice(&p);
            v
        })
        .collect()
}

/// The archive a pickle corpus entry is read from.
pub fn pickle_archive(entry: &[u8]) -> Vec<u8> {
    let sets = storage_sets();
    let (set, pkl) = match entry.split_first() {
        Some((&i, rest)) if !sets.is_empty() => (&sets[usize::from(i) % sets.len()], rest),
        _ => return great_weights::pth_archive_bytes("archive", entry, &[]),
    };
    let refs: Vec<(&str, &[u8])> = set
        .iter()
        .map(|(k, v)| (k.as_str(), v.as_slice()))
        .collect();
    great_weights::pth_archive_bytes("archive", pkl, &refs)
}

fn pfm_seeds() -> Vec<Vec<u8>> {
    let vals: Vec<f32> = (0..12).map(|i| i as f32 * 0.5 - 1.0).collect();
    let mut out = vec![
        great_io::encode_pfm(3, 4, &vals),
        great_io::encode_pfm(1, 1, &[f32::INFINITY]),
    ];
    // colour, big-endian
    let mut pf = b"PF\n2 2\n1.0\n".to_vec();
    for i in 0..12 {
        pf.extend_from_slice(&(i as f32).to_be_bytes());
    }
    out.push(pf);
    out.push(b"Pf 1 2 -1\n\0\0\0\0\0\0\x80\x3f".to_vec());
    out
}

fn image_seeds() -> Vec<Vec<u8>> {
    use image::{DynamicImage, ImageBuffer, ImageFormat};
    let rgb = DynamicImage::ImageRgb8(ImageBuffer::from_fn(5, 4, |x, y| {
        image::Rgb([x as u8 * 40, y as u8 * 60, 7])
    }));
    let gray16 = DynamicImage::ImageLuma16(ImageBuffer::from_fn(3, 3, |x, y| {
        image::Luma([(x * 9000 + y * 300) as u16])
    }));
    let rgba = DynamicImage::ImageRgba8(ImageBuffer::from_fn(4, 2, |x, _| {
        image::Rgba([x as u8, 1, 2, 128])
    }));
    let mut out = Vec::new();
    for (img, fmt) in [
        (&rgb, ImageFormat::Png),
        (&gray16, ImageFormat::Png),
        (&rgba, ImageFormat::Png),
        (&rgb, ImageFormat::Jpeg),
        (&rgb, ImageFormat::Tiff),
        (&rgb, ImageFormat::Pnm),
        (&gray16, ImageFormat::Tiff),
    ] {
        let mut buf = Cursor::new(Vec::new());
        if img.write_to(&mut buf, fmt).is_ok() {
            out.push(buf.into_inner());
        }
    }
    if let Ok(b) = std::fs::read(testdata().join("igev/crop27x61_left.png")) {
        out.push(b);
    }
    out
}

fn keylist_seeds() -> Vec<Vec<u8>> {
    let mut out = Vec::new();
    for m in ["great_igev", "great_raft", "great_selective"] {
        if let Ok(text) = std::fs::read_to_string(testdata().join(format!("keys/{m}.txt"))) {
            let head: Vec<&str> = text.lines().take(40).collect();
            out.push(head.join("\n").into_bytes());
        }
    }
    out.push(b"a\t[]\tfloat32\r\nb.num_batches_tracked\t[1, 2]\tint64\n\n".to_vec());
    out
}
