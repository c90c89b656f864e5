use super::*;
use crate::category::{CLASS_DOOR, CLASS_WALL, Category};
use crate::category::{CLASS_FLOOR, CLASS_NONE};
use crate::house::{House, Object, Room, RoomType, Wall};
use crate::scene::NO_ROOM;

fn mat() -> Material {
    Material { color: [180, 170, 160], pattern: Pattern::Plain, scale: 0.3 }
}

/// A 4 x 4 m room with one 1 m cube (a dresser) centred at (3, 2).
fn one_room() -> House {
    let walls = vec![
        Wall { a: [0.0, 0.0], b: [4.0, 0.0], thickness: 0.1 },
        Wall { a: [4.0, 0.0], b: [4.0, 4.0], thickness: 0.1 },
        Wall { a: [4.0, 4.0], b: [0.0, 4.0], thickness: 0.1 },
        Wall { a: [0.0, 4.0], b: [0.0, 0.0], thickness: 0.1 },
    ];
    House {
        version: 1,
        seed: None,
        width: 4.0,
        depth: 4.0,
        wall_height: 2.5,
        rooms: vec![Room {
            id: 0,
            kind: RoomType::Bedroom,
            min: [0.0, 0.0],
            max: [4.0, 4.0],
            floor: mat(),
            wall: mat(),
        }],
        walls,
        doors: vec![],
        objects: vec![Object {
            id: 0,
            category: Category::Dresser,
            position: [3.0, 2.0],
            elevation: 0.0,
            rotation: 0,
            size: [1.0, 1.0, 1.0],
            color: [100, 60, 40],
            pattern: Pattern::Plain,
            room: 0,
        }],
    }
}

fn renderer(house: &House) -> Renderer {
    Renderer::new(Arc::new(Scene::new(house)), Camera::default())
}

#[test]
fn depth_matches_the_analytic_hit_of_the_centre_rays() {
    let house = one_room();
    let r = renderer(&house);
    let mut f = Frame::new(64, 64);
    // looking east from (1, 2): the cube's west face is at x = 2.5
    r.render(Pose { x: 1.0, y: 2.0, yaw: 0.0 }, &mut f);
    let mid = 32 * 64 + 32;
    assert!((f.depth[mid] - 1.5).abs() < 1e-4, "depth {}", f.depth[mid]);
    assert_eq!(f.semantic[mid], Category::Dresser.class_id());
    // a row well above the cube's top (z = 1) at column 32 hits the east wall (inner face x = 3.95)
    let top = 20 * 64 + 32;
    assert!((f.depth[top] - 2.95).abs() < 1e-3, "depth {}", f.depth[top]);
    assert_eq!(f.semantic[top], CLASS_WALL);
    // every depth re-projects to a point on the surface its class says
    let cam = Camera::default();
    let foc = cam.focal();
    for row in 0..64 {
        for col in 0..64 {
            let p = row * 64 + col;
            let t = f.depth[p];
            let x = (col as f32 + 0.5 - 32.0) / foc;
            let y = (row as f32 + 0.5 - 32.0) / foc;
            let (wx, wy, wz) = (1.0 + t, 2.0 - x * t, 0.9 - y * t);
            match f.semantic[p] {
                c if c == CLASS_FLOOR => assert!(wz.abs() < 1e-3, "floor z {wz}"),
                c if c == CLASS_CEILING => assert!((wz - 2.5).abs() < 1e-3),
                c if c == CLASS_WALL => assert!(wx > 3.94 || !(0.06..=3.94).contains(&wy), "wall at {wx},{wy}"),
                _ => {
                    let on_face = (wx - 2.5).abs() < 1e-3
                        || (wz - 1.0).abs() < 1e-3
                        || (wy - 1.5).abs() < 1e-3
                        || (wy - 2.5).abs() < 1e-3;
                    assert!(on_face && (2.499..=3.501).contains(&wx) && wz <= 1.001, "cube at {wx},{wy},{wz}");
                }
            }
        }
    }
}

/// Two boxes whose tops lie in one plane and overlap: where both tops are the nearest surface
/// the depth test ties, and the lower box index wins, in views along an axis (the box-major
/// trace) and off them (the grid walk) alike, though the other box is entered nearer.
#[test]
fn a_tie_at_a_row_goes_to_the_lower_box_index() {
    let mut house = one_room();
    let low = |category, x: f32, color| Object {
        category,
        position: [x, 2.0],
        size: [1.0, 1.0, 0.6],
        color,
        ..house.objects[0].clone()
    };
    // the nightstand (listed first: the lower index) starts 0.3 m behind the dresser
    house.objects = vec![low(Category::Nightstand, 3.3, [40, 90, 160]), low(Category::Dresser, 3.0, [100, 60, 40])];
    let (first, second) = (Category::Nightstand.class_id(), Category::Dresser.class_id());
    let r = renderer(&house);
    let foc = Camera::default().focal();
    for yaw in [0.0, 0.002] {
        let mut f = Frame::new(64, 64);
        r.render(Pose { x: 1.0, y: 2.0, yaw }, &mut f);
        let (mut tied, mut alone) = (0, 0);
        for row in 32..64 {
            let p = row * 64 + 32;
            let (t, y) = (f.depth[p], (row as f32 + 0.5 - 32.0) / foc);
            // the pixels on the tops' plane: both tops over x in (2.8, 3.5), the dresser's alone
            // over (2.5, 2.8)
            let (x, z) = (1.0 + t, 0.9 - y * t);
            if (z - 0.6).abs() > 1e-3 {
                continue;
            }
            if x > 2.85 && x < 3.45 {
                assert_eq!(f.semantic[p], first, "yaw {yaw} row {row} at x {x}");
                tied += 1;
            } else if x > 2.55 && x < 2.75 {
                assert_eq!(f.semantic[p], second, "yaw {yaw} row {row} at x {x}");
                alone += 1;
            }
        }
        assert!(tied > 0 && alone > 0, "yaw {yaw}: {tied} tied rows, {alone} of the dresser alone");
    }
}

#[test]
fn top_faces_are_seen_from_above_and_counts_agree_with_the_image() {
    let mut house = one_room();
    house.objects[0].size[2] = 0.5;
    let r = renderer(&house);
    let mut f = Frame::new(64, 64);
    let pose = Pose { x: 1.5, y: 2.0, yaw: 0.0 };
    r.render(pose, &mut f);
    let class = Category::Dresser.class_id();
    let n = f.semantic.iter().filter(|&&c| c == class).count() as u32;
    assert!(n > 100);
    assert_eq!(r.count_class(pose, class), n);
    let mut sem = vec![0; 64 * 64];
    r.render_semantic(pose, &mut sem);
    assert_eq!(sem, f.semantic);
    // some cube pixels lie on its top (z = 0.5) beyond the front face
    let foc = Camera::default().focal();
    let tops = (0..64 * 64)
        .filter(|&p| {
            f.semantic[p] == class && {
                let y = ((p / 64) as f32 + 0.5 - 32.0) / foc;
                (0.9 - y * f.depth[p] - 0.5).abs() < 1e-3 && f.depth[p] > 1.0 + 1e-3
            }
        })
        .count();
    assert!(tops > 20, "{tops} top pixels");
}

#[test]
fn same_pose_gives_identical_bytes_and_views_turn_with_the_heading() {
    let house = one_room();
    let r = renderer(&house);
    let state = State { x: 5, y: 10, heading: 0 };
    let mut a: [Frame; 4] = std::array::from_fn(|_| Frame::new(64, 64));
    let mut b = a.clone();
    r.render_cross_views(state, &mut a);
    r.render_cross_views(state, &mut b);
    assert_eq!(a, b);
    // the front view sees the cube, the back view does not
    let class = Category::Dresser.class_id();
    assert!(a[0].semantic.contains(&class));
    assert!(!a[2].semantic.contains(&class));
    let mut single = Frame::new(64, 64);
    r.render(State { heading: 3, ..state }.into(), &mut single);
    assert_eq!(single, a[1]);
}

#[test]
fn any_resolution_and_field_of_view_render() {
    let house = one_room();
    let cam = Camera { width: 97, height: 31, hfov_deg: 60.0, eye_height: 1.2 };
    assert!(cam.validate().is_ok());
    let r = Renderer::new(Arc::new(Scene::new(&house)), cam);
    let mut f = Frame::new(1, 1);
    r.render(Pose { x: 1.0, y: 1.0, yaw: 0.7 }, &mut f);
    assert_eq!((f.width, f.height, f.rgb.len()), (97, 31, 97 * 31 * 3));
    assert!(f.depth.iter().all(|d| d.is_finite() && *d > 0.0));
    assert!(!f.semantic.contains(&CLASS_NONE));
    assert!(Camera { width: 0, ..cam }.validate().is_err());
    assert!(Camera { hfov_deg: 180.0, ..cam }.validate().is_err());
}

/// A brute-force per-pixel 3-D ray caster: every box, the floor and the ceiling, nearest hit.
fn reference(scene: &Scene, cam: &Camera, pose: Pose) -> (Vec<f32>, Vec<u8>) {
    let foc = cam.focal();
    let (fwd, right) = pose.axes();
    let (w, h) = (cam.width, cam.height);
    let eye = cam.eye_height;
    let mut depth = vec![0.0; w * h];
    let mut class = vec![0; w * h];
    for row in 0..h {
        let y = (row as f32 + 0.5 - h as f32 / 2.0) / foc;
        for col in 0..w {
            let x = (col as f32 + 0.5 - w as f32 / 2.0) / foc;
            let d = [fwd[0] + x * right[0], fwd[1] + x * right[1]];
            let (mut best, mut best_class) = (FAR, CLASS_NONE);
            let plane = if y > 0.0 {
                Some((eye / y, CLASS_FLOOR))
            } else if y < 0.0 {
                Some(((scene.wall_height - eye) / -y, CLASS_CEILING))
            } else {
                None
            };
            if let Some((t, c)) = plane {
                best = t;
                let room = scene.room_index(pose.x + t * d[0], pose.y + t * d[1]);
                best_class = if room == NO_ROOM { CLASS_NONE } else { c };
            }
            for b in &scene.boxes {
                let mut t_in = f32::NEG_INFINITY;
                let mut t_out = f32::INFINITY;
                let mut miss = false;
                for (o, dd, lo, hi) in [
                    (pose.x, d[0], b.min[0], b.max[0]),
                    (pose.y, d[1], b.min[1], b.max[1]),
                    (eye, -y, b.min[2], b.max[2]),
                ] {
                    if dd == 0.0 {
                        miss |= o < lo || o > hi;
                    } else {
                        let (a, c) = ((lo - o) / dd, (hi - o) / dd);
                        t_in = t_in.max(a.min(c));
                        t_out = t_out.min(a.max(c));
                    }
                }
                if !miss && t_in < t_out && t_in > NEAR && t_in < best {
                    best = t_in;
                    best_class = b.class;
                }
            }
            depth[row * w + col] = best;
            class[row * w + col] = best_class;
        }
    }
    (depth, class)
}

#[test]
fn the_column_renderer_agrees_with_a_per_pixel_ray_caster() {
    use crate::episode::World;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (mut pixels, mut class_diff, mut depth_diff) = (0usize, 0usize, 0usize);
    for seed in 0..4 {
        let world = World::new(crate::procgen::generate(seed)).unwrap();
        let free: Vec<State> = world.nav().free_states().collect();
        for cam in [Camera::default(), Camera { width: 41, height: 23, hfov_deg: 75.0, eye_height: 1.1 }] {
            let r = Renderer::new(world.scene().clone(), cam);
            let mut f = Frame::new(1, 1);
            for k in 0..40 {
                let s = free[rng.random_range(0..free.len())];
                let mut pose = Pose::from(s);
                if k % 2 == 1 {
                    pose.yaw = rng.random_range(0.0..std::f32::consts::TAU);
                }
                if k % 10 == 4 {
                    // outside the house, looking in: rays that enter through the outer walls'
                    // corners, which stick out of the floor plan
                    pose.x = -1.5;
                    pose.yaw = rng.random_range(-1.2..1.2);
                }
                r.render(pose, &mut f);
                let (depth, class) = reference(world.scene(), &cam, pose);
                for p in 0..depth.len() {
                    pixels += 1;
                    class_diff += usize::from(f.semantic[p] != class[p]);
                    depth_diff += usize::from((f.depth[p] - depth[p]).abs() > 1e-4 * depth[p].max(1.0));
                }
            }
        }
    }
    assert!(pixels > 100_000);
    // only pixels whose ray grazes an edge shared by two boxes may disagree
    assert!(class_diff * 10_000 <= pixels, "{class_diff} of {pixels} pixels differ in class");
    assert!(depth_diff * 10_000 <= pixels, "{depth_diff} of {pixels} pixels differ in depth");
    eprintln!("class differs at {class_diff}, depth at {depth_diff} of {pixels} pixels");
}

/// Every kernel backend this CPU runs.
fn backends() -> Vec<Simd> {
    let all = [Simd::Scalar, Simd::Sse2, Simd::Avx2];
    all.into_iter().filter(|&s| s.supported() == s).collect()
}

#[allow(clippy::too_many_arguments)]
fn depth_test_with(simd: Simd, depth: &mut [f32], keys: &mut [u32], r0: usize, r1: usize, t: f32, key: u32) {
    match Kernels::new(simd) {
        Kernels::Scalar(l) => depth_test(l, depth, keys, r0, r1, t, key),
        #[cfg(target_arch = "x86_64")]
        Kernels::Sse2(l) => depth_test(l, depth, keys, r0, r1, t, key),
        #[cfg(target_arch = "x86_64")]
        Kernels::Avx2(l) => depth_test(l, depth, keys, r0, r1, t, key),
    }
}

#[test]
fn the_vector_depth_test_matches_the_scalar_one() {
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let (mut changed, mut kept) = (0, 0);
    for simd in backends() {
        for n in 0..40 {
            let depth: Vec<f32> = (0..n + PAD).map(|_| rng.random_range(0.0..4.0)).collect();
            let keys: Vec<u32> = (0..n + PAD).map(|_| rng.random::<u32>()).collect();
            let r0 = rng.random_range(0..=n);
            let r1 = rng.random_range(r0..=n);
            let (t, key) = (rng.random_range(0.0..4.0), rng.random::<u32>());
            let (mut d, mut k) = (depth.clone(), keys.clone());
            depth_test_with(simd, &mut d, &mut k, r0, r1, t, key);
            for i in 0..n + PAD {
                let nearer = (r0..r1).contains(&i) && t < depth[i];
                assert_eq!(d[i].to_bits(), if nearer { t } else { depth[i] }.to_bits(), "{simd:?} row {i}");
                assert_eq!(k[i], if nearer { key } else { keys[i] });
                changed += usize::from(nearer);
                kept += usize::from(!nearer && (r0..r1).contains(&i));
            }
        }
    }
    assert!(changed > 100 && kept > 100, "{changed} {kept}");
}

#[test]
fn every_kernel_backend_renders_identical_bytes() {
    use crate::episode::World;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    let backends = backends();
    eprintln!("backends on this CPU: {backends:?}");
    assert!(backends.contains(&Simd::Scalar) && backends.contains(&Simd::detect()));
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let cams = [
        Camera::default(),
        Camera { width: 41, height: 23, hfov_deg: 75.0, eye_height: 1.1 },
        Camera { width: 24, height: 67, hfov_deg: 120.0, eye_height: 0.3 },
        Camera { width: 3, height: 2, hfov_deg: 60.0, eye_height: 2.2 },
    ];
    let (mut textured, mut compared) = (0, 0);
    for seed in [2, 9] {
        let world = World::new(crate::procgen::generate(seed)).unwrap();
        let free: Vec<State> = world.nav().free_states().collect();
        for cam in cams {
            let rs: Vec<Renderer> =
                backends.iter().map(|&b| Renderer::new(world.scene().clone(), cam).with_simd(b)).collect();
            for (r, &b) in rs.iter().zip(&backends) {
                assert_eq!(r.simd(), b);
            }
            for k in 0..12 {
                let mut pose = Pose::from(free[rng.random_range(0..free.len())]);
                if k % 2 == 1 {
                    pose.yaw = rng.random_range(0.0..std::f32::consts::TAU);
                    pose.x += rng.random_range(-0.3..0.3);
                }
                let frames: Vec<Frame> = rs
                    .iter()
                    .map(|r| {
                        let mut f = Frame::new(1, 1);
                        r.render(pose, &mut f);
                        f
                    })
                    .collect();
                let sems: Vec<Vec<u8>> = rs
                    .iter()
                    .map(|r| {
                        let mut s = vec![0; cam.width * cam.height];
                        r.render_semantic(pose, &mut s);
                        s
                    })
                    .collect();
                for (f, s) in frames.iter().zip(&sems) {
                    assert_eq!(f.rgb, frames[0].rgb, "{pose:?} {cam:?}");
                    assert_eq!(f.semantic, frames[0].semantic);
                    let bits = |f: &Frame| f.depth.iter().map(|d| d.to_bits()).collect::<Vec<_>>();
                    assert_eq!(bits(f), bits(&frames[0]));
                    assert_eq!(s, &frames[0].semantic);
                    compared += 1;
                }
                for class in [CLASS_WALL, CLASS_DOOR, Category::Bed.class_id(), Category::Sofa.class_id()] {
                    let n = frames[0].semantic.iter().filter(|&&c| c == class).count() as u32;
                    for r in &rs {
                        assert_eq!(r.count_class(pose, class), n);
                    }
                }
                // texture variety within runs shows in the colours
                let colours: std::collections::BTreeSet<&[u8]> = frames[0].rgb.chunks(3).collect();
                textured += usize::from(colours.len() > 40);
            }
        }
    }
    assert!(compared >= 2 * 4 * 12);
    assert!(textured > 10, "{textured}");
}

#[test]
fn semantics_and_counts_agree_with_full_frames_in_generated_houses() {
    use crate::episode::World;
    let world = World::new(crate::procgen::generate(5)).unwrap();
    let r = Renderer::new(world.scene().clone(), Camera::default());
    let mut f = Frame::new(64, 64);
    let mut sem = vec![0; 64 * 64];
    let mut seen = 0;
    for s in world.nav().free_states().step_by(37) {
        let pose = Pose::from(s);
        r.render(pose, &mut f);
        r.render_semantic(pose, &mut sem);
        assert_eq!(sem, f.semantic);
        for class in [
            CLASS_WALL,
            Category::Bed.class_id(),
            Category::Sofa.class_id(),
            Category::DiningChair.class_id(),
            CLASS_DOOR,
        ] {
            let n = f.semantic.iter().filter(|&&c| c == class).count() as u32;
            assert_eq!(r.count_class(pose, class), n);
            seen += usize::from(n > 0);
        }
        assert!(f.depth.iter().all(|d| d.is_finite() && *d > 0.0));
    }
    assert!(seen > 20);
}

/// FNV-1a over bytes.
fn fnv(h: &mut u64, bytes: &[u8]) {
    for &b in bytes {
        *h = (*h ^ u64::from(b)).wrapping_mul(0x100_0000_01b3);
    }
}

/// A hash of the frames, semantic images and class counts of many poses (grid states as the
/// benchmark renders them, off-grid ones at any yaw) with several cameras, in every backend.
fn output_hash(simd: Simd) -> u64 {
    use crate::episode::World;
    use crate::procgen::{Split, generate_split};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    let cams = [
        Camera::default(),
        Camera { width: 41, height: 23, hfov_deg: 75.0, eye_height: 1.1 },
        Camera { width: 24, height: 67, hfov_deg: 120.0, eye_height: 0.3 },
        Camera { width: 130, height: 9, hfov_deg: 160.0, eye_height: 2.2 },
    ];
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for index in 0..3 {
        let world = World::new(generate_split(Split::Train, index).unwrap()).unwrap();
        let free: Vec<State> = world.nav().free_states().collect();
        let mut rng = ChaCha8Rng::seed_from_u64(17 + index);
        for (ci, cam) in cams.into_iter().enumerate() {
            let r = Renderer::new(world.scene().clone(), cam).with_simd(simd);
            let mut f = Frame::new(1, 1);
            let mut sem = vec![0; cam.width * cam.height];
            let n = if ci == 0 { 160 } else { 24 };
            for k in 0..n {
                let mut pose = Pose::from(free[rng.random_range(0..free.len())]);
                if k % 3 == 1 {
                    pose.yaw = rng.random_range(0.0..std::f32::consts::TAU);
                    pose.x += rng.random_range(-0.3..0.3);
                    pose.y += rng.random_range(-0.3..0.3);
                } else if k % 9 == 2 {
                    // outside the house, looking in
                    pose.x = -1.5;
                    pose.yaw = rng.random_range(-1.2..1.2);
                }
                r.render(pose, &mut f);
                fnv(&mut h, &f.rgb);
                fnv(&mut h, &f.semantic);
                for d in &f.depth {
                    fnv(&mut h, &d.to_bits().to_le_bytes());
                }
                r.render_semantic(pose, &mut sem);
                fnv(&mut h, &sem);
                for class in [CLASS_WALL, CLASS_DOOR, Category::Bed.class_id()] {
                    fnv(&mut h, &r.count_class(pose, class).to_le_bytes());
                }
            }
        }
    }
    h
}

/// The hash of the renderer's output: every optimisation must keep the bytes. Recorded before
/// the speed work of issue 2 (0x17da_e502_416c_9e4b) and changed once since, when the bucket grid
/// gained its margin: views from outside the house used to miss the outer walls' corners.
const OUTPUT_HASH: u64 = 0xa4e8_076e_d6fd_1bb2;

#[test]
fn every_backend_renders_the_recorded_bytes() {
    for simd in backends() {
        let h = output_hash(simd);
        eprintln!("{simd:?}: {h:#018x}");
        assert_eq!(h, OUTPUT_HASH, "{simd:?}");
    }
}

#[test]
fn room_rectangles_hold_only_their_room_and_cover_most_of_it() {
    for seed in 0..4 {
        let scene = Scene::new(&crate::procgen::generate(seed));
        let r = Renderer::new(Arc::new(scene.clone()), Camera::default());
        assert_eq!(r.room_rects.len(), scene.floors.len());
        let mut covered = 0;
        for (room, &[x0, y0, x1, y1]) in r.room_rects.iter().enumerate() {
            for gy in y0..=y1 {
                for gx in x0..=x1 {
                    let cell = scene.room_grid[gy as usize * scene.room_nx + gx as usize];
                    assert_eq!(usize::from(cell), room, "seed {seed} cell {gx},{gy}");
                    covered += 1;
                }
            }
        }
        // the fast path of `run_room` applies to most floor points
        let rooms = scene.room_grid.iter().filter(|&&c| c != NO_ROOM).count();
        assert!(covered * 10 > rooms * 7, "seed {seed}: {covered} of {rooms} cells");
    }
}

#[test]
fn the_box_major_trace_finds_the_grid_walks_crossings() {
    use crate::episode::World;
    use crate::procgen::{Split, generate_split};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    let cams = [
        Camera::default(),
        Camera { width: 40, height: 23, hfov_deg: 75.0, eye_height: 1.1 },
        Camera { width: 130, height: 9, hfov_deg: 160.0, eye_height: 2.2 },
    ];
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let (mut views, mut crossings, mut ties_dropped) = (0, 0, 0);
    for index in 0..3 {
        let world = World::new(generate_split(Split::Val, index).unwrap()).unwrap();
        let free: Vec<State> = world.nav().free_states().collect();
        for cam in cams {
            for simd in backends() {
                let r = Renderer::new(world.scene().clone(), cam).with_simd(simd);
                let mut s = Scratch::default();
                s.fit(cam.width, cam.height, r.boxes.len());
                for k in 0..60 {
                    let mut pose = Pose::from(free[rng.random_range(0..free.len())]);
                    match k % 4 {
                        // off the grid, and from outside the house looking in
                        1 => pose.x += rng.random_range(-0.5..0.5),
                        2 => (pose.x, pose.yaw) = (-1.5, 0.0),
                        3 => (pose.y, pose.yaw) = (world.scene().depth + 2.0, -std::f32::consts::FRAC_PI_2),
                        _ => {}
                    }
                    assert!(trace_quarter_with(&r, pose, &mut s), "{pose:?} looks along an axis");
                    let (dirs, spans, xs) = (s.dirs.clone(), s.spans.clone(), s.crossings.clone());
                    r.trace_columns(pose, &mut s);
                    assert_eq!(dirs, s.dirs, "{pose:?}");
                    for c in 0..cam.width {
                        let key = |q: &Crossing| (q.index, q.face, q.t_in.to_bits(), q.t_out.to_bits(), q.rows);
                        // both in box order; compared sorted by entry depth, so that the wall
                        // (the deepest) comes last
                        let by_depth = |v: &[Crossing]| {
                            assert!(v.windows(2).all(|p| p[0].index < p[1].index), "{pose:?} column {c}");
                            let mut v: Vec<_> = v.iter().map(key).collect();
                            v.sort_by(|p, q| f32::from_bits(p.2).total_cmp(&f32::from_bits(q.2)).then(p.0.cmp(&q.0)));
                            v
                        };
                        let ours = by_depth(&xs[spans[c].0 as usize..spans[c].1 as usize]);
                        let walk = by_depth(&s.crossings[s.spans[c].0 as usize..s.spans[c].1 as usize]);
                        // the same crossings in front of the nearest wall; at its depth, the walk
                        // keeps the boxes it happened to visit before the wall, this trace all
                        let wall = |v: &[(u32, u32, u32, u32, [u32; 2])]| v.last().map(|x| f32::from_bits(x.2));
                        assert_eq!(wall(&ours), wall(&walk), "{pose:?} {simd:?} column {c}");
                        let front = |v: &[(u32, u32, u32, u32, [u32; 2])]| {
                            v.iter().filter(|x| Some(f32::from_bits(x.2)) < wall(v)).copied().collect::<Vec<_>>()
                        };
                        assert_eq!(front(&ours), front(&walk), "{pose:?} {simd:?} column {c}");
                        let ties = walk.iter().filter(|x| !front(&walk).contains(x));
                        assert!(ties.clone().all(|x| ours.contains(x)), "{pose:?} {simd:?} column {c}");
                        ties_dropped += ours.len() - walk.len();
                    }
                    views += 1;
                    crossings += s.crossings.len();
                }
            }
        }
    }
    assert!(crossings > views * 20, "{crossings} crossings in {views} views");
    eprintln!("{views} views, {crossings} crossings; the walk dropped {ties_dropped} boxes at their wall's depth");
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
fn quarter_avx2(r: &Renderer, l: lanes::Avx2, pose: Pose, s: &mut Scratch) -> bool {
    r.trace_quarter(l, pose, s)
}

/// `Renderer::trace_quarter` with the renderer's own kernels.
fn trace_quarter_with(r: &Renderer, pose: Pose, s: &mut Scratch) -> bool {
    match r.kernels {
        Kernels::Scalar(l) => r.trace_quarter(l, pose, s),
        #[cfg(target_arch = "x86_64")]
        Kernels::Sse2(l) => r.trace_quarter(l, pose, s),
        // SAFETY: the token proves that this CPU has AVX2
        #[cfg(target_arch = "x86_64")]
        Kernels::Avx2(l) => unsafe { quarter_avx2(r, l, pose, s) },
    }
}

#[test]
fn views_off_the_axes_and_odd_widths_take_the_grid_walk() {
    let r = renderer(&one_room());
    let odd = Renderer::new(r.scene().clone(), Camera { width: 63, ..Camera::default() });
    let mut s = Scratch::default();
    s.fit(64, 64, r.boxes.len());
    let along = Pose { x: 1.0, y: 2.0, yaw: std::f32::consts::PI };
    assert!(r.trace_quarter(Scalar, along, &mut s));
    assert!(!r.trace_quarter(Scalar, Pose { yaw: 0.3, ..along }, &mut s));
    // the middle column of an odd width looks straight ahead: its ray has no lateral component
    s.fit(63, 64, r.boxes.len());
    assert!(!odd.trace_quarter(Scalar, along, &mut s));
}

/// A column that crosses more boxes than the box-major trace has slots for sends the frame to
/// the grid walk, in every backend, and it still renders what a per-pixel ray caster sees.
#[test]
fn a_column_with_more_crossings_than_slots_takes_the_grid_walk() {
    let mut house = one_room();
    // 30 thin boards in a row across the view, 8 cm apart, each taller than the one before
    house.objects = (0..30)
        .map(|k| Object {
            id: k,
            position: [1.2 + 0.08 * k as f32, 2.0],
            size: [0.02, 0.6, 0.1 + 0.02 * k as f32],
            ..house.objects[0].clone()
        })
        .collect();
    let pose = Pose { x: 1.0, y: 2.0, yaw: 0.0 };
    let mut frames = Vec::new();
    for simd in backends() {
        let r = renderer(&house).with_simd(simd);
        let mut s = Scratch::default();
        s.fit(64, 64, r.boxes.len());
        assert!(!trace_quarter_with(&r, pose, &mut s), "{simd:?}: the middle columns cross all 30 boards");
        let mut f = Frame::new(64, 64);
        r.render(pose, &mut f);
        frames.push(f);
    }
    assert!(frames.windows(2).all(|p| p[0] == p[1]), "the backends disagree");
    let (_, class) = reference(&Scene::new(&house), &Camera::default(), pose);
    let differ = frames[0].semantic.iter().zip(&class).filter(|(a, b)| a != b).count();
    assert!(differ * 100 <= class.len(), "{differ} pixels differ in class from the ray caster");
    assert!(frames[0].semantic.contains(&Category::Dresser.class_id()));
}

/// (A ray from a pose at infinity used to walk the grid for billions of steps per column.)
#[test]
fn poses_that_are_not_finite_render_without_panicking_or_hanging() {
    let r = renderer(&one_room());
    let mut f = Frame::new(64, 64);
    let mut sem = vec![0; 64 * 64];
    for v in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1.0e30, -1.0e30] {
        for yaw in [0.0, std::f32::consts::FRAC_PI_2, 0.4, v] {
            for pose in [Pose { x: v, y: 2.0, yaw }, Pose { x: 2.0, y: v, yaw }] {
                for simd in backends() {
                    let r = r.clone().with_simd(simd);
                    r.render(pose, &mut f);
                    r.render_semantic(pose, &mut sem);
                    r.count_class(pose, CLASS_WALL);
                }
            }
        }
    }
}
