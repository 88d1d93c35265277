//! The batch loader: shapes, augmentation ranges, reproducibility, eval mode.

use fusionloc::data::{
    color_jitter, hsv_to_rgb, rgb_to_hsv, ColorJitter, Dataset, Loader, LoaderConfig,
};
use fusionloc::model::preprocess::{InputSpec, PreprocessConfig};
use fusionloc::sensor::{decode_image, LaserScan};
use fusionloc::sim::{self, CameraSpec, GenerateOptions, Site, SiteSpec};
use rand::SeedableRng;

fn dataset() -> (tempfile::TempDir, Dataset) {
    let d = tempfile::tempdir().unwrap();
    let site = Site::from_spec(SiteSpec::rect_room("ld", 8.0, 6.0, 6)).unwrap();
    let o = GenerateOptions {
        seed: 4,
        people: 1,
        camera: CameraSpec::default().scaled(105, 60),
        ..Default::default()
    };
    sim::generate(&site, &o, d.path(), &|_| {}).unwrap();
    let ds = Dataset::open(d.path()).unwrap();
    (d, ds)
}

/// The train and eval splits together (12 samples).
fn all_samples(ds: &Dataset) -> Vec<fusionloc::data::Sample> {
    ds.split("train")
        .unwrap()
        .into_iter()
        .chain(ds.split("eval").unwrap())
        .collect()
}

fn pre() -> PreprocessConfig {
    PreprocessConfig {
        image_size: 32,
        num_points: 64,
        min_valid_points: 4,
        ..Default::default()
    }
}

fn both(p: &PreprocessConfig) -> InputSpec {
    InputSpec::both(p.clone())
}

fn collect(l: &Loader, epoch: u64) -> Vec<fusionloc::data::Batch> {
    l.epoch(epoch).map(|b| b.unwrap()).collect()
}

#[test]
fn train_batches_have_the_right_shapes_and_stay_in_range() {
    let (_d, ds) = dataset();
    let p = pre();
    let mut cfg = LoaderConfig::train(4, 11);
    cfg.workers = 2;
    let l = Loader::new(ds.split("train").unwrap(), &both(&p), cfg.clone()).unwrap();
    assert_eq!(l.num_batches(), 1, "6 samples, batch 4, drop_last");
    let b = collect(&l, 0);
    assert_eq!(b.len(), 1);
    let b = &b[0];
    assert_eq!(b.len(), 4);
    assert_eq!(b.images.len(), 4 * 3 * 32 * 32);
    assert_eq!(b.points.len(), 4 * 64 * 2);
    assert_eq!(b.stamps.len(), 4);
    assert!(b.seqs.iter().all(|s| s == "seq-01"));
    let plane = 32 * 32;
    for (k, v) in b.images.iter().enumerate() {
        let c = (k / plane) % 3;
        let lo = (0.0 - p.mean[c]) / p.std[c] - 1e-5;
        let hi = (1.0 - p.mean[c]) / p.std[c] + 1e-5;
        assert!(
            *v >= lo && *v <= hi,
            "value {v} of channel {c} outside [{lo}, {hi}]"
        );
    }
    // Scans go through the model's scan preprocessing unchanged.
    for (j, &i) in b.indices.iter().enumerate() {
        let scan = LaserScan::read_file(&l.samples()[i].scan).unwrap();
        let want = p.prepare_scan(&scan).unwrap();
        assert_eq!(&b.points[j * 128..(j + 1) * 128], &want[..]);
    }
}

#[test]
fn shuffling_and_augmentation_are_reproducible_per_epoch() {
    let (_d, ds) = dataset();
    let p = pre();
    let samples = all_samples(&ds);
    let mut cfg = LoaderConfig::train(3, 5);
    cfg.workers = 1;
    let one = Loader::new(samples.clone(), &both(&p), cfg.clone()).unwrap();
    cfg.workers = 3;
    cfg.prefetch = 1;
    let three = Loader::new(samples.clone(), &both(&p), cfg.clone()).unwrap();
    let e0 = collect(&one, 0);
    assert_eq!(e0.len(), 4);
    assert_eq!(
        e0,
        collect(&three, 0),
        "worker count does not change batches"
    );
    assert_eq!(e0, collect(&one, 0), "an epoch replays identically");
    let e1 = collect(&one, 1);
    assert_ne!(e0, e1, "another epoch, another order and augmentation");
    let order0: Vec<usize> = e0.iter().flat_map(|b| b.indices.clone()).collect();
    let mut sorted = order0.clone();
    sorted.sort();
    assert_eq!(
        sorted,
        (0..12).collect::<Vec<_>>(),
        "each sample once per epoch"
    );
    assert_ne!(order0, (0..12).collect::<Vec<_>>(), "shuffled");
    // Dropping an epoch early stops its workers cleanly.
    let mut it = three.epoch(2);
    assert!(it.next().unwrap().is_ok());
    drop(it);
}

/// The decode cache changes nothing but the work: the same batches with it
/// on, off and too small for one sample; it fills during the first epoch,
/// stays within its budget, and later epochs read from it (the files are
/// deleted after the first epoch and the batches are still the same).
#[test]
fn the_decode_cache_gives_the_same_batches_and_keeps_to_its_budget() {
    let (d, ds) = dataset();
    let p = pre();
    let samples = all_samples(&ds);
    let mut cfg = LoaderConfig::train(3, 5);
    cfg.workers = 2;
    cfg.cache_bytes = 0;
    let off = Loader::new(samples.clone(), &both(&p), cfg.clone()).unwrap();
    cfg.cache_bytes = 1000;
    let tiny = Loader::new(samples.clone(), &both(&p), cfg.clone()).unwrap();
    cfg.cache_bytes = 64 << 20;
    let on = Loader::new(samples.clone(), &both(&p), cfg.clone()).unwrap();
    assert_eq!(on.cached_bytes(), 0);
    let (want0, want1) = (collect(&off, 0), collect(&off, 1));
    assert_eq!(collect(&tiny, 0), want0, "a budget below one sample");
    assert_eq!(tiny.cached_bytes(), 0);
    assert_eq!(collect(&on, 0), want0, "first epoch, filling the cache");
    // 12 samples of 105x60 RGB and a scan each
    let filled = on.cached_bytes();
    assert!(filled >= 12 * 105 * 60 * 3, "{filled} bytes cached");
    assert!(filled <= 64 << 20);
    // later epochs come from memory: the files are gone
    for smp in &samples {
        std::fs::remove_file(&smp.image).unwrap();
        std::fs::remove_file(&smp.scan).unwrap();
    }
    assert_eq!(collect(&on, 1), want1, "second epoch, from the cache");
    assert_eq!(on.cached_bytes(), filled);
    assert!(
        off.epoch(1).any(|b| b.is_err()),
        "no cache: the files are read again"
    );
    drop(d);
}

#[test]
fn eval_is_centre_crop_without_jitter_in_dataset_order() {
    let (_d, ds) = dataset();
    let p = pre();
    let eval = ds.split("eval").unwrap();
    let l = Loader::new(eval.clone(), &both(&p), LoaderConfig::eval(4)).unwrap();
    let a = collect(&l, 0);
    assert_eq!(a.iter().map(|b| b.len()).collect::<Vec<_>>(), [4, 2]);
    assert_eq!(a, collect(&l, 7), "eval batches do not depend on the epoch");
    let order: Vec<usize> = a.iter().flat_map(|b| b.indices.clone()).collect();
    assert_eq!(order, (0..6).collect::<Vec<_>>());
    for (i, s) in eval.iter().enumerate() {
        let img =
            decode_image(&std::fs::read(&s.image).unwrap(), None, &Default::default()).unwrap();
        let want = p.prepare_image(&img).unwrap();
        let got = &a[i / 4].images[(i % 4) * 3072..(i % 4 + 1) * 3072];
        assert_eq!(got, &want[..], "sample {i}: eval = serving preprocessing");
    }
    // Training augmentation changes the same sample's image.
    let t = Loader::new(eval, &both(&p), LoaderConfig::train(2, 1)).unwrap();
    let img_t = t.prepare(0, 0).unwrap().image;
    assert_ne!(&img_t[..], &a[0].images[..3072]);
}

#[test]
fn a_scan_only_model_gets_no_images_and_the_same_points() {
    let (_d, ds) = dataset();
    let p = pre();
    let eval = ds.split("eval").unwrap();
    let full = Loader::new(eval.clone(), &both(&p), LoaderConfig::eval(4)).unwrap();
    let scan_only = InputSpec {
        image: false,
        ..both(&p)
    };
    let l = Loader::new(eval, &scan_only, LoaderConfig::train(3, 2)).unwrap();
    for b in collect(&l, 0) {
        assert!(b.images.is_empty(), "images are neither decoded nor sent");
        for (j, &i) in b.indices.iter().enumerate() {
            let want = full.prepare(i, 0).unwrap().points;
            assert_eq!(&b.points[j * 128..(j + 1) * 128], &want[..]);
        }
    }
}

#[test]
fn color_jitter_follows_torchvision_semantics() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let base = image::RgbImage::from_fn(16, 16, |x, y| {
        image::Rgb([(x * 15) as u8, (y * 15) as u8, 128])
    });
    // Zero strengths are the identity.
    let mut same = base.clone();
    let none = ColorJitter {
        brightness: 0.0,
        contrast: 0.0,
        saturation: 0.0,
        hue: 0.0,
    };
    color_jitter(&mut same, &none, &mut rng);
    assert_eq!(same, base);
    // Saturation only: grey stays grey.
    let mut grey = image::RgbImage::from_pixel(4, 4, image::Rgb([100, 100, 100]));
    let sat = ColorJitter {
        saturation: 0.7,
        ..none
    };
    color_jitter(&mut grey, &sat, &mut rng);
    assert!(grey.pixels().all(|p| p.0 == [100, 100, 100]));
    // Brightness only: every pixel scales by one factor in [0.3, 1.7].
    let mut bright = image::RgbImage::from_pixel(4, 4, image::Rgb([100, 50, 20]));
    let br = ColorJitter {
        brightness: 0.7,
        ..none
    };
    color_jitter(&mut bright, &br, &mut rng);
    let f = bright.get_pixel(0, 0).0[0] as f32 / 100.0;
    assert!((0.29..=1.71).contains(&f), "{f}");
    assert!(bright.pixels().all(|p| p == bright.get_pixel(0, 0)));
    // The paper's jitter changes images but keeps them valid 8-bit images.
    let mut j = base.clone();
    color_jitter(&mut j, &ColorJitter::PAPER, &mut rng);
    assert_ne!(j, base);
    // HSV round trip.
    for c in [
        [1.0, 0.0, 0.0],
        [0.2, 0.6, 0.9],
        [0.5, 0.5, 0.5],
        [0.9, 0.8, 0.1],
    ] {
        let (h, s, v) = rgb_to_hsv(c);
        let back = hsv_to_rgb(h, s, v);
        for k in 0..3 {
            assert!((back[k] - c[k]).abs() < 1e-5, "{c:?} -> {back:?}");
        }
    }
    let (h, _, _) = rgb_to_hsv([0.0, 1.0, 1.0]);
    assert!((h - 0.5).abs() < 1e-6, "cyan is half way round from red");
}
