#![cfg(all(not(target_arch = "wasm32"), feature = "viewer"))]
//! The wgpu viewer draws the same pixels as the CPU rasterizer: the CLI's
//! overlay (a real prediction's layout: frames, boxes, trajectory, labels,
//! narration) rendered offscreen through wgpu (Vulkan or GL; lavapipe on a
//! machine without a GPU, see scripts/setup.sh) must equal
//! `Scene::rasterize` byte for byte.

use egopm::render::scene::{Image, Overlay, Scene, CYAN, WHITE};

fn frame(size: u32, seed: u32) -> Image {
    let rgb: Vec<u8> = (0..size * size * 3).map(|i: u32| (i.wrapping_mul(2654435761).wrapping_add(seed) >> 13) as u8).collect();
    Image::from_rgb(size, size, &rgb).unwrap()
}

fn compare(sc: &Scene) {
    let cpu = sc.rasterize();
    let (gpu, adapter) = egopm::render::gpu::render_offscreen(sc).expect("wgpu renders offscreen");
    assert_eq!(gpu.len(), cpu.len());
    let diff: Vec<usize> = (0..cpu.len()).filter(|&i| cpu[i] != gpu[i]).collect();
    assert!(
        diff.is_empty(),
        "{adapter}: {} of {} bytes differ; first at pixel ({}, {}): cpu {:?} gpu {:?}",
        diff.len(),
        cpu.len(),
        (diff[0] / 4) as u32 % sc.width,
        (diff[0] / 4) as u32 / sc.width,
        &cpu[diff[0] / 4 * 4..][..4],
        &gpu[diff[0] / 4 * 4..][..4]
    );
    eprintln!("{adapter}: {}x{} identical", sc.width, sc.height);
}

#[test]
fn gpu_draws_the_overlay_like_the_cpu() {
    let mut o = Overlay::new(64, true).unwrap();
    o.input = Some(frame(64, 1));
    o.frames = [Some(frame(64, 2)), Some(frame(64, 3))];
    o.inputs = [vec![[0.1, 0.12, 0.3, 0.31]], vec![[0.22, 0.2, 0.4, 0.45]]];
    o.predicted = vec![vec![[0.35, 0.33, 0.55, 0.6]], vec![[0.5, 0.45, 0.7, 0.8], [0.0, 0.9, 0.1, 1.0]]];
    o.labels[1] = "t=2: step 3 of 8".into();
    o.narrations = vec!["t=2: the gripper moves toward the puck".into(), "t=3: the gripper pushes the puck".into()];
    compare(&o.scene().unwrap());
}

#[test]
fn gpu_draws_large_images_lines_and_clipped_quads_like_the_cpu() {
    let mut sc = Scene::new(300, 200, [5, 6, 7, 255]).unwrap();
    // 1:1 and stretched by different integer factors (a non-integer scale
    // puts some pixel centres exactly between texels, where rasterizers may
    // round either way; the viewer only shows images at integer scales)
    sc.image(frame(128, 9), 10.0, 12.0, 128.0, 128.0);
    let wide = Image::new(32, 16, (0..32 * 16 * 4).map(|i| (i * 37 % 251) as u8).collect()).unwrap();
    sc.image(wide, 140.0, 20.0, 96.0, 64.0);
    sc.line((3.0, 190.0), (290.0, 4.0), 2.0, CYAN);
    sc.fill(-20.0, -20.0, 15.0, 9.0, WHITE);
    sc.fill(280.0, 150.0, 900.0, 900.0, WHITE);
    sc.text(100.0, 100.0, "Ego-PM é?", WHITE);
    compare(&sc);
}
