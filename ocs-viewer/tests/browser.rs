//! The replay page in a real browser: headless Chromium opens the file from `file://`, seeks to
//! a time through the page's URL hook (`#t=…`, which calls `ocsReplay.seek`), and
//! - reports `ok` in `#ocs-status` (no script error) and, in `#ocs-probe`, feet positions it
//!   computed that match `Hyq::feet_positions`;
//! - draws the robot: a screenshot differs from one of the same scene without the robot
//!   (`&hide=robot`) over much of the robot's screen bounding box;
//! - reports an error in `#ocs-status` for data it cannot read.
//!
//! Skipped, with a notice, when no Chromium is installed — unless `OCS_REQUIRE_CHROMIUM=1`
//! (as in `.ci/run`), where a missing browser fails the test. `OCS_CHROMIUM` names the binary.

mod common;

use common::{state, synthetic_run};
use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

const WIDTH: u32 = 960;
const HEIGHT: u32 = 600;

fn find_chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("OCS_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    for dir in std::env::split_paths(&path) {
        for name in [
            "chromium",
            "chromium-browser",
            "google-chrome",
            "google-chrome-stable",
        ] {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

/// Runs Chromium headless on `url` with `extra` flags; returns stdout. Fails after 40 s.
/// Output goes through files: a dumped DOM is larger than a pipe's buffer.
fn chromium(bin: &Path, profile: &Path, url: &str, extra: &[String]) -> String {
    let (out_path, err_path) = (profile.join("stdout.txt"), profile.join("stderr.txt"));
    let mut child = Command::new(bin)
        .args([
            "--headless",
            "--disable-gpu",
            "--no-sandbox",
            "--no-first-run",
            "--disable-extensions",
            "--hide-scrollbars",
            "--force-device-scale-factor=1",
            "--virtual-time-budget=5000",
            &format!("--window-size={WIDTH},{HEIGHT}"),
            &format!("--user-data-dir={}", profile.display()),
        ])
        .args(extra)
        .arg(url)
        .stdin(Stdio::null())
        .stdout(std::fs::File::create(&out_path).unwrap())
        .stderr(std::fs::File::create(&err_path).unwrap())
        .spawn()
        .expect("start chromium");
    let start = Instant::now();
    let status = loop {
        if let Some(status) = child.try_wait().expect("wait for chromium") {
            break status;
        }
        if start.elapsed() > Duration::from_secs(40) {
            let _ = child.kill();
            let _ = child.wait();
            panic!("chromium did not finish within 40 s on {url}");
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(
        status.success(),
        "chromium failed on {url}: {}",
        std::fs::read_to_string(&err_path).unwrap_or_default()
    );
    std::fs::read_to_string(&out_path).unwrap()
}

/// Text of the element with `id` in a dumped DOM (entities of text nodes undone).
fn element_text(dom: &str, id: &str) -> String {
    let at = dom
        .find(&format!("id=\"{id}\""))
        .unwrap_or_else(|| panic!("#{id} in the DOM"));
    let start = at + dom[at..].find('>').unwrap() + 1;
    let end = start + dom[start..].find("</").unwrap();
    dom[start..end]
        .replace("&lt;", "<")
        .replace("&gt;", ">")
        .replace("&nbsp;", "\u{a0}")
        .replace("&amp;", "&")
}

fn screenshot(bin: &Path, profile: &Path, url: &str, png: &Path) -> (u32, u32, Vec<u8>) {
    let _ = std::fs::remove_file(png);
    chromium(
        bin,
        profile,
        url,
        &[format!("--screenshot={}", png.display())],
    );
    let decoder = png::Decoder::new(std::fs::File::open(png).expect("screenshot written"));
    let mut reader = decoder.read_info().expect("PNG header");
    let mut buf = vec![0; reader.output_buffer_size()];
    let info = reader.next_frame(&mut buf).expect("PNG data");
    let channels = info.color_type.samples();
    assert!(channels >= 3, "{:?}", info.color_type);
    // To RGB.
    let rgb = buf[..info.buffer_size()]
        .chunks(channels)
        .flat_map(|p| [p[0], p[1], p[2]])
        .collect();
    (info.width, info.height, rgb)
}

#[test]
fn chromium_draws_the_robot() {
    let Some(bin) = find_chromium() else {
        if std::env::var("OCS_REQUIRE_CHROMIUM").as_deref() == Ok("1") {
            panic!("OCS_REQUIRE_CHROMIUM=1 but no chromium binary found (set OCS_CHROMIUM or install chromium)");
        }
        eprintln!("NOTICE: browser test skipped: no chromium binary on PATH (set OCS_CHROMIUM, or OCS_REQUIRE_CHROMIUM=1 to fail)");
        return;
    };
    let clock = Instant::now();
    let dir = PathBuf::from(env!("CARGO_TARGET_TMPDIR")).join("ocs-viewer-browser");
    let profile = dir.join("profile");
    std::fs::create_dir_all(&profile).unwrap();
    let (hyq, _frames, replay) = synthetic_run(2.0, 0.01, 5, 20);
    let html = dir.join("replay.html");
    replay.write_html(&html).unwrap();
    let seek = 1.15;
    let url = format!("file://{}#t={seek}", html.display());

    // The page ran without error, drew a frame, and computes the model's feet.
    let dom = chromium(&bin, &profile, &url, &["--dump-dom".into()]);
    let status = element_text(&dom, "ocs-status");
    assert_eq!(status, "ok", "page status");
    let probe: Value = serde_json::from_str(&element_text(&dom, "ocs-probe")).expect("probe JSON");
    assert!((probe["t"].as_f64().unwrap() - seek).abs() < 1e-9);
    let frame = probe["frame"].as_u64().unwrap();
    assert!((114..=115).contains(&frame), "frame {frame}");
    let model = hyq.feet_positions(&state(&hyq, seek));
    for (l, foot) in probe["feet"].as_array().unwrap().iter().enumerate() {
        let drawn: Vec<f64> = foot
            .as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_f64().unwrap())
            .collect();
        let err = (0..3)
            .map(|i| (drawn[i] - model[l][i]).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-3, "leg {l}: page {drawn:?}, model {:?}", model[l]);
    }
    let bbox: Vec<f64> = probe["bbox"]
        .as_array()
        .expect("robot bounding box")
        .iter()
        .map(|v| v.as_f64().unwrap())
        .collect();
    println!("robot on screen at {bbox:?}");
    assert!(
        bbox[0] >= 0.0 && bbox[1] >= 0.0 && bbox[2] <= WIDTH as f64 && bbox[3] <= HEIGHT as f64
    );
    assert!(
        bbox[2] - bbox[0] > 100.0 && bbox[3] - bbox[1] > 80.0,
        "robot too small: {bbox:?}"
    );

    // The robot's pixels differ from the empty scene's.
    let (w, h, with) = screenshot(&bin, &profile, &url, &dir.join("robot.png"));
    let (w2, h2, without) = screenshot(
        &bin,
        &profile,
        &format!("{url}&hide=robot"),
        &dir.join("empty.png"),
    );
    assert_eq!((w, h), (WIDTH, HEIGHT));
    assert_eq!((w2, h2), (w, h));
    let (x0, y0, x1, y1) = (
        bbox[0] as u32,
        bbox[1] as u32,
        bbox[2].ceil() as u32,
        bbox[3].ceil() as u32,
    );
    let (mut inside, mut differ) = (0usize, 0usize);
    for y in y0..y1.min(h) {
        for x in x0..x1.min(w) {
            let i = 3 * (y * w + x) as usize;
            inside += 1;
            let d = (0..3)
                .map(|c| with[i + c].abs_diff(without[i + c]))
                .max()
                .unwrap();
            if d > 24 {
                differ += 1;
            }
        }
    }
    let share = differ as f64 / inside as f64;
    println!(
        "{:.0}% of the robot's box differs from the empty scene",
        100.0 * share
    );
    assert!(
        share > 0.2,
        "only {:.1}% of the robot's box was drawn",
        100.0 * share
    );
    // The empty scene is not blank: sky (top middle) and ground (lower left) differ.
    let px = |img: &[u8], x: u32, y: u32| -> [u8; 3] {
        let i = 3 * (y * w + x) as usize;
        [img[i], img[i + 1], img[i + 2]]
    };
    let (sky, ground) = (px(&without, w / 2, 3), px(&without, 5, 3 * h / 4));
    assert!(
        (0..3).map(|c| sky[c].abs_diff(ground[c])).max().unwrap() > 8,
        "sky {sky:?} and ground {ground:?}"
    );

    // The status is meaningful: a page with data it cannot read says so.
    let broken = dir.join("broken.html");
    let text = std::fs::read_to_string(&html).unwrap();
    std::fs::write(
        &broken,
        text.replacen("\"format\":\"ocs-replay/1\"", "\"format\":\"bogus\"", 1),
    )
    .unwrap();
    let dom = chromium(
        &bin,
        &profile,
        &format!("file://{}", broken.display()),
        &["--dump-dom".into()],
    );
    let status = element_text(&dom, "ocs-status");
    assert!(
        status.starts_with("error: ") && status.contains("bogus"),
        "{status}"
    );
    println!("browser test took {:.1} s", clock.elapsed().as_secs_f64());
}
