//! Deterministic sampling of one house: states, renders and labels for each kind.
//!
//! All random choices (states, targets, actions, jitter) are drawn first, in order, from one
//! generator seeded by (seed, kind, split, house index); the renders and maps are then computed in
//! parallel into fixed slots, so the bytes do not depend on the thread count.

use std::collections::BTreeMap;
use std::f32::consts::FRAC_PI_2;

use cogmap_sim::category::{Category, num_classes};
use cogmap_sim::episode::World;
use cogmap_sim::nav::{Action, State};
use cogmap_sim::procgen::{Split, generate_split, house_seed};
use cogmap_sim::render::{Frame, Pose, Renderer};
use cogmap_sim::scene::Scene;
use cogmap_sim::seed::splitmix64 as mix;
use cogmap_sim::topdown::{free_space_map, semantic_pyramid_at};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::error::DatasetError;
use crate::kind::Kind;
use crate::samples::{
    MAP_FREE, MAP_OCCUPIED, MapperSamples, NUM_ACTIONS, PlannerSamples, SCALES, Samples, SegmenterSamples, VIEWS,
};
use crate::spec::{DistanceSampling, SampleConfig};

/// Samples `count` samples of `kind` from house `house_index` of `split`. Deterministic: the same
/// arguments give the same bytes, whatever the thread count. Used by `write` for each house and by
/// validation on held-out houses (e.g. `Split::Val`).
///
/// - Mapper: reachable grid states (the largest connected free region, 4 headings), drawn without
///   repeats until every state has been used; the 4 cross-views and the free-space map (0 occupied,
///   1 free).
/// - Segmenter: the same states; the front view (or all 4 cross-views with
///   `segmenter_cross_views`) and its per-pixel class ids.
/// - Planner: a target drawn uniformly among the house's usable targets, then an oracle distance
///   drawn uniformly among the distances present (so near states are as common as far ones), then a
///   state at that distance; the 3-scale semantic maps, the target, one optimal action drawn
///   uniformly among the optimal ones, and the mask of all of them.
pub fn sample_house(
    kind: Kind,
    split: Split,
    house_index: u64,
    count: usize,
    seed: u64,
    cfg: &SampleConfig,
) -> Result<Samples, DatasetError> {
    cfg.validate()?;
    let house = generate_split(split, house_index)?;
    let world = World::new(house).map_err(|source| DatasetError::Env { split, index: house_index, source })?;
    let mut rng = house_rng(kind, split, house_index, seed)?;
    let _span = tracing::debug_span!("sample_house", %kind, %split, house_index, count).entered();
    match kind {
        Kind::Mapper => sample_mapper(&world, split, house_index, count, cfg, &mut rng).map(Samples::Mapper),
        Kind::Segmenter => sample_segmenter(&world, split, house_index, count, cfg, &mut rng).map(Samples::Segmenter),
        Kind::Planner => sample_planner(&world, split, house_index, count, cfg, &mut rng).map(Samples::Planner),
    }
}

/// The generator of one house: its seed mixes the dataset seed, the kind and the house's own seed
/// (unique per split and index), so houses are independent of each other and of the order in
/// which they are processed.
fn house_rng(kind: Kind, split: Split, index: u64, seed: u64) -> Result<ChaCha8Rng, DatasetError> {
    let s = mix(mix(mix(seed) ^ kind.id()) ^ house_seed(split, index)?);
    Ok(ChaCha8Rng::seed_from_u64(s))
}

/// The free states of the largest 4-connected free region (ties: the lowest label), 4 headings each.
fn reachable_states(world: &World) -> Vec<State> {
    let nav = world.nav();
    let (labels, n) = nav.components();
    let mut sizes = vec![0usize; n as usize];
    for &l in &labels {
        if let Some(c) = sizes.get_mut(l as usize) {
            *c += 1;
        }
    }
    let Some(best) = (0..sizes.len()).max_by(|&a, &b| sizes[a].cmp(&sizes[b]).then(b.cmp(&a))) else {
        return Vec::new();
    };
    nav.free_states().filter(|s| nav.cell_index(s.x, s.y).is_some_and(|i| labels[i] as usize == best)).collect()
}

/// `count` indices into `0..len`: shuffled rounds of every index, so states repeat only once all
/// have been used.
fn draw_indices(rng: &mut ChaCha8Rng, len: usize, count: usize) -> Vec<usize> {
    let mut out = Vec::with_capacity(count);
    let mut round: Vec<usize> = (0..len).collect();
    while out.len() < count && len > 0 {
        round.shuffle(rng);
        out.extend(round.iter().take(count - out.len()));
    }
    out
}

/// A drawn state with its optional off-grid offset (dx, dy in metres, dyaw in radians).
#[derive(Clone, Copy, Debug)]
struct Drawn {
    state: State,
    jitter: Option<(f32, f32, f32)>,
}

impl Drawn {
    /// The pose of cross-view `k` (0 front, 1 right, 2 back, 3 left), exactly as
    /// `Renderer::render_cross_views` poses it when there is no jitter.
    fn view_pose(&self, k: usize) -> Pose {
        let s = self.state;
        match self.jitter {
            None => {
                let heading = (usize::from(s.heading) + [0, 3, 2, 1][k % 4]) % 4;
                Pose::from(State { heading: heading as u8, ..s })
            }
            Some((dx, dy, dyaw)) => {
                let [x, y] = s.position();
                Pose { x: x + dx, y: y + dy, yaw: s.yaw() + dyaw - k as f32 * FRAC_PI_2 }
            }
        }
    }
}

/// Draws `count` states among the reachable ones, with jitter if the config asks for it.
fn draw_states(
    world: &World,
    split: Split,
    index: u64,
    count: usize,
    cfg: &SampleConfig,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<Drawn>, DatasetError> {
    let states = reachable_states(world);
    if states.is_empty() {
        return Err(DatasetError::NoFreeStates { split, index });
    }
    let picks = draw_indices(rng, states.len(), count);
    let (jm, jy) = (cfg.jitter_m, cfg.jitter_yaw_deg.to_radians());
    let uniform = |rng: &mut ChaCha8Rng, r: f32| if r > 0.0 { rng.random_range(-r..=r) } else { 0.0 };
    Ok(picks
        .into_iter()
        .map(|i| {
            let jitter = cfg.jittered().then(|| (uniform(rng, jm), uniform(rng, jm), uniform(rng, jy)));
            Drawn { state: states[i], jitter }
        })
        .collect())
}

/// Row-major interleaved RGB (`h * w * 3`) to channel-first planes (`3 * h * w`).
fn rgb_to_planes(rgb: &[u8], out: &mut [u8]) {
    let hw = out.len() / 3;
    let (r, rest) = out.split_at_mut(hw);
    let (g, b) = rest.split_at_mut(hw);
    for (p, px) in rgb.chunks_exact(3).take(hw).enumerate() {
        r[p] = px[0];
        g[p] = px[1];
        b[p] = px[2];
    }
}

fn sample_mapper(
    world: &World,
    split: Split,
    index: u64,
    count: usize,
    cfg: &SampleConfig,
    rng: &mut ChaCha8Rng,
) -> Result<MapperSamples, DatasetError> {
    let drawn = draw_states(world, split, index, count, cfg, rng)?;
    let size = cfg.image_size;
    let mut out = MapperSamples {
        n: count,
        image_size: size,
        map_cells: cfg.map_cells,
        views: vec![0; count * VIEWS * 3 * size * size],
        maps: vec![0; count * cfg.map_cells * cfg.map_cells],
    };
    let renderer = Renderer::new(world.scene().clone(), cfg.camera());
    let spec = cfg.map_spec();
    let (vp, mp) = (out.views_per_sample(), out.map_per_sample());
    out.views.par_chunks_mut(vp).zip(out.maps.par_chunks_mut(mp)).zip(drawn.par_iter()).for_each_init(
        || Frame::new(size, size),
        |frame, ((views, map), d)| {
            for (k, plane) in views.chunks_exact_mut(3 * size * size).enumerate() {
                renderer.render(d.view_pose(k), frame);
                rgb_to_planes(&frame.rgb, plane);
            }
            // the env's map has 1 = occupied; the mapper's channel order is (occupied, free)
            free_space_map(world.scene(), d.view_pose(0), spec, map);
            for v in map.iter_mut() {
                *v = if *v != 0 { MAP_OCCUPIED } else { MAP_FREE };
            }
        },
    );
    Ok(out)
}

fn sample_segmenter(
    world: &World,
    split: Split,
    index: u64,
    count: usize,
    cfg: &SampleConfig,
    rng: &mut ChaCha8Rng,
) -> Result<SegmenterSamples, DatasetError> {
    let per_state = if cfg.segmenter_cross_views { VIEWS } else { 1 };
    let drawn = draw_states(world, split, index, count.div_ceil(per_state), cfg, rng)?;
    let jobs: Vec<(Drawn, usize)> =
        drawn.iter().flat_map(|&d| (0..per_state).map(move |k| (d, k))).take(count).collect();
    let size = cfg.image_size;
    let mut out = SegmenterSamples {
        n: count,
        image_size: size,
        images: vec![0; count * 3 * size * size],
        labels: vec![0; count * size * size],
    };
    let renderer = Renderer::new(world.scene().clone(), cfg.camera());
    let (ip, lp) = (out.image_per_sample(), out.labels_per_sample());
    out.images.par_chunks_mut(ip).zip(out.labels.par_chunks_mut(lp)).zip(jobs.par_iter()).for_each_init(
        || Frame::new(size, size),
        |frame, ((image, labels), (d, k))| {
            renderer.render(d.view_pose(*k), frame);
            rgb_to_planes(&frame.rgb, image);
            labels.copy_from_slice(&frame.semantic);
        },
    );
    Ok(out)
}

/// One target's sampling table: the target, oracle, and the non-goal reachable states grouped
/// by oracle distance (ascending).
struct TargetTable {
    target: Category,
    goals: std::sync::Arc<cogmap_sim::episode::Goals>,
    /// (distance, states at that distance), ascending.
    by_distance: Vec<(u32, Vec<State>)>,
    /// Ranges of `by_distance` whose distances fall in the bins 1-2, 3-4, 5-8, 9-16, ...
    bins: Vec<std::ops::Range<usize>>,
    /// Every non-goal reachable state.
    states: Vec<State>,
}

/// The non-empty doubling bins (1-2, 3-4, 5-8, 9-16, ...) of ascending distances, as index ranges.
fn doubling_bins(by_distance: &[(u32, Vec<State>)]) -> Vec<std::ops::Range<usize>> {
    // bin of d: ceil(log2(d)), with 1 and 2 together
    let bin = |d: u32| (u32::BITS - (d.max(2) - 1).leading_zeros()).max(1);
    let mut bins: Vec<std::ops::Range<usize>> = Vec::new();
    for (i, (d, _)) in by_distance.iter().enumerate() {
        match bins.last_mut() {
            Some(r) if bin(by_distance[r.start].0) == bin(*d) => r.end = i + 1,
            _ => bins.push(i..i + 1),
        }
    }
    bins
}

/// One planner draw: a state, its target and the oracle's optimal actions there.
#[derive(Clone, Debug)]
struct PlannerDraw {
    state: State,
    target: Category,
    /// The chosen optimal action.
    action: Action,
    /// Every optimal action.
    optimal: Vec<Action>,
}

/// Draws the planner's (target, state, action) triples; see `sample_house`.
fn planner_draws(
    world: &World,
    split: Split,
    index: u64,
    count: usize,
    cfg: &SampleConfig,
    rng: &mut ChaCha8Rng,
) -> Result<Vec<PlannerDraw>, DatasetError> {
    let camera = cfg.camera();
    let kind = cfg.planner_goal;
    let nav = world.nav();
    let mut tables = Vec::new();
    for target in world.targets_for(kind, &camera).into_iter().filter(|&t| cfg.planner_targets.allows(t)) {
        let goals = world.goals(target, kind, &camera).map_err(|source| DatasetError::Env { split, index, source })?;
        let mut by: BTreeMap<u32, Vec<State>> = BTreeMap::new();
        for s in nav.free_states() {
            if let Some(d) = goals.oracle.distance(s).filter(|&d| d > 0) {
                by.entry(d).or_default().push(s);
            }
        }
        if !by.is_empty() {
            let by_distance: Vec<(u32, Vec<State>)> = by.into_iter().collect();
            let states = by_distance.iter().flat_map(|(_, ring)| ring.iter().copied()).collect();
            tables.push(TargetTable { target, goals, bins: doubling_bins(&by_distance), by_distance, states });
        }
    }
    if tables.is_empty() {
        return Err(DatasetError::NoTargets { split, index });
    }
    let mut draws = Vec::with_capacity(count);
    for _ in 0..count {
        let t = &tables[rng.random_range(0..tables.len())];
        let state = match cfg.planner_distances {
            DistanceSampling::UniformState => t.states[rng.random_range(0..t.states.len())],
            DistanceSampling::UniformDistance => {
                let ring = &t.by_distance[rng.random_range(0..t.by_distance.len())].1;
                ring[rng.random_range(0..ring.len())]
            }
            DistanceSampling::LogDistance => {
                let bin = &t.bins[rng.random_range(0..t.bins.len())];
                let ring = &t.by_distance[rng.random_range(bin.clone())].1;
                ring[rng.random_range(0..ring.len())]
            }
        };
        let optimal = t.goals.oracle.optimal_actions(nav, state);
        // a reachable non-goal state always has a neighbour one step closer
        let Some(&action) = optimal.get(rng.random_range(0..optimal.len().max(1))) else {
            return Err(DatasetError::Internal(format!("the oracle gave no optimal action at {state:?}")));
        };
        draws.push(PlannerDraw { state, target: t.target, action, optimal });
    }
    Ok(draws)
}

fn sample_planner(
    world: &World,
    split: Split,
    index: u64,
    count: usize,
    cfg: &SampleConfig,
    rng: &mut ChaCha8Rng,
) -> Result<PlannerSamples, DatasetError> {
    let draws = planner_draws(world, split, index, count, cfg, rng)?;
    let mut optimal = vec![0u8; count * NUM_ACTIONS];
    for (flags, d) in optimal.chunks_exact_mut(NUM_ACTIONS).zip(&draws) {
        for a in &d.optimal {
            flags[a.index()] = 1;
        }
    }
    let classes = num_classes();
    let cells = cfg.planner_cells;
    let mut out = PlannerSamples {
        n: count,
        classes,
        cells,
        maps: Vec::new(),
        targets: draws.iter().map(|d| d.target.class_id()).collect(),
        actions: draws.iter().map(|d| d.action.index() as u8).collect(),
        optimal,
    };
    out.maps = vec![0; count * out.maps_per_sample()];
    let scene = world.scene();
    let one = cells * cells * classes;
    out.maps.par_chunks_mut(SCALES * one).zip(draws.par_iter()).for_each_init(
        || vec![0u8; SCALES * one],
        |cell_major, (maps, d)| planner_maps(scene, d.state, cells, &cfg.planner_extents_m, cell_major, maps),
    );
    Ok(out)
}

/// The 3-scale semantic maps of a state, class axis first: `semantic_pyramid` computes them
/// cell-major (i, j, class) into `scratch`, and they are transposed to (class, i, j) per scale.
fn planner_maps(scene: &Scene, state: State, cells: usize, extents: &[f32], scratch: &mut [u8], out: &mut [u8]) {
    let classes = num_classes();
    let one = cells * cells * classes;
    semantic_pyramid_at(scene, Pose::from(state), cells, extents, scratch);
    for (src, dst) in scratch.chunks_exact(one).zip(out.chunks_exact_mut(one)) {
        for (cell, classes_of_cell) in src.chunks_exact(classes).enumerate() {
            for (c, &v) in classes_of_cell.iter().enumerate() {
                dst[c * cells * cells + cell] = v;
            }
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    use cogmap_sim::nav::{BLOCK_HEIGHT, Oracle};
    use cogmap_sim::render::Frame;

    fn world(index: u64) -> World {
        World::new(generate_split(Split::Train, index).unwrap()).unwrap()
    }

    fn small() -> SampleConfig {
        SampleConfig { image_size: 16, planner_cells: 8, map_cells: 16, map_extent_m: 1.6, ..SampleConfig::default() }
    }

    #[test]
    fn mapper_views_are_the_cross_views_and_maps_are_free_at_the_agent() {
        let cfg = small();
        let (split, index, seed, n) = (Split::Train, 1, 3, 24);
        let samples = sample_house(Kind::Mapper, split, index, n, seed, &cfg).unwrap().into_mapper().unwrap();
        samples.validate().unwrap();
        // the same draws, rendered independently through render_cross_views
        let w = world(index);
        let drawn =
            draw_states(&w, split, index, n, &cfg, &mut house_rng(Kind::Mapper, split, index, seed).unwrap()).unwrap();
        let renderer = Renderer::new(w.scene().clone(), cfg.camera());
        let mut frames: [Frame; 4] = std::array::from_fn(|_| Frame::new(16, 16));
        let (hw, vp, mp) = (16 * 16, samples.views_per_sample(), samples.map_per_sample());
        let (mut occupied, mut free_at_agent) = (0, 0);
        for (i, d) in drawn.iter().enumerate() {
            assert!(d.jitter.is_none());
            renderer.render_cross_views(d.state, &mut frames);
            let views = &samples.views[i * vp..(i + 1) * vp];
            for (k, f) in frames.iter().enumerate() {
                for p in [0, 37, 100, hw - 1] {
                    for c in 0..3 {
                        assert_eq!(views[(k * 3 + c) * hw + p], f.rgb[p * 3 + c], "sample {i} view {k} px {p} ch {c}");
                    }
                }
            }
            let map = &samples.maps[i * mp..(i + 1) * mp];
            // a 16-cell map of 1.6 m: the 4 cells around the centre touch the agent, and are free
            // unless something overhangs it above the blocking height (a door's lintel)
            let [x, y] = d.state.position();
            let overhung = w.scene().boxes.iter().any(|b| {
                b.min[2] >= BLOCK_HEIGHT
                    && b.min[0] < x + 0.1
                    && x - 0.1 < b.max[0]
                    && b.min[1] < y + 0.1
                    && y - 0.1 < b.max[1]
            });
            if !overhung {
                free_at_agent += 1;
                for (r, c) in [(7, 7), (7, 8), (8, 7), (8, 8)] {
                    assert_eq!(map[r * 16 + c], MAP_FREE, "sample {i}: the agent's own cell is free");
                }
            }
            occupied += map.iter().filter(|&&v| v == MAP_OCCUPIED).count();
        }
        assert!(occupied > 0, "walls and furniture show up as occupied");
        assert!(free_at_agent > n / 2, "{free_at_agent} of {n} samples stand under nothing");
        // the four views of a state differ (they look in four directions)
        assert_ne!(samples.views[..3 * hw], samples.views[3 * hw..6 * hw]);
    }

    #[test]
    fn jitter_moves_views_off_the_grid_but_keeps_the_agent_free() {
        let cfg = SampleConfig { jitter_m: 0.1, jitter_yaw_deg: 10.0, ..small() };
        let plain = sample_house(Kind::Mapper, Split::Train, 2, 12, 0, &small()).unwrap().into_mapper().unwrap();
        let jit = sample_house(Kind::Mapper, Split::Train, 2, 12, 0, &cfg).unwrap().into_mapper().unwrap();
        assert_ne!(plain.views, jit.views);
        for map in jit.maps.chunks_exact(jit.map_per_sample()) {
            assert!([(7, 7), (7, 8), (8, 7), (8, 8)].iter().any(|(r, c)| map[r * 16 + c] == MAP_FREE));
        }
        assert!(matches!(
            sample_house(Kind::Mapper, Split::Train, 2, 1, 0, &SampleConfig { jitter_m: 0.5, ..small() }),
            Err(DatasetError::InvalidSpec(_))
        ));
    }

    #[test]
    fn segmenter_labels_are_class_ids_of_the_rendered_views() {
        let cfg = SampleConfig { segmenter_cross_views: true, ..small() };
        let (split, index, seed) = (Split::Train, 3, 9);
        let s = sample_house(Kind::Segmenter, split, index, 10, seed, &cfg).unwrap().into_segmenter().unwrap();
        s.validate().unwrap();
        assert_eq!(s.n, 10);
        let classes = cogmap_sim::category::num_classes();
        assert!(s.labels.iter().all(|&c| usize::from(c) < classes));
        let distinct: std::collections::BTreeSet<u8> = s.labels.iter().copied().collect();
        assert!(distinct.len() >= 4, "{distinct:?}");
        // samples 0..4 are the 4 cross-views of the first drawn state
        let w = world(index);
        let drawn =
            draw_states(&w, split, index, 3, &cfg, &mut house_rng(Kind::Segmenter, split, index, seed).unwrap())
                .unwrap();
        let renderer = Renderer::new(w.scene().clone(), cfg.camera());
        let mut frames: [Frame; 4] = std::array::from_fn(|_| Frame::new(16, 16));
        renderer.render_cross_views(drawn[0].state, &mut frames);
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(&s.labels[k * 256..(k + 1) * 256], &f.semantic[..], "view {k}");
            assert_eq!(s.images[k * 768 + 5], f.rgb[5 * 3], "view {k} red plane");
        }
    }

    #[test]
    fn planner_labels_are_optimal_by_an_independent_oracle_and_distances_are_balanced() {
        let cfg = small();
        let (split, index, seed, n) = (Split::Train, 0, 5, 300);
        let w = world(index);
        let draws =
            planner_draws(&w, split, index, n, &cfg, &mut house_rng(Kind::Planner, split, index, seed).unwrap())
                .unwrap();
        let nav = w.nav();
        let mut near = 0;
        let mut near_all = (0, 0);
        for d in &draws {
            let goals = w.goals(d.target, cfg.planner_goal, &cfg.camera()).unwrap();
            let oracle = Oracle::new(nav, &goals.states);
            let dist = oracle.distance(d.state).unwrap();
            assert!(dist > 0, "never a goal state");
            let (next, collided) = nav.step(d.state, d.action);
            assert!(!collided);
            assert_eq!(oracle.distance(next), Some(dist - 1), "the labelled action reduces the distance by one");
            for a in Action::ALL {
                let closer = oracle.distance(nav.step(d.state, a).0) == Some(dist - 1);
                assert_eq!(d.optimal.contains(&a), closer, "{a:?} at {:?}", d.state);
            }
            near += usize::from(dist <= 8);
        }
        // among all reachable non-goal states of the targets, near ones are rare; the draws balance them
        for t in w.targets_for(cfg.planner_goal, &cfg.camera()) {
            let g = w.goals(t, cfg.planner_goal, &cfg.camera()).unwrap();
            for s in nav.free_states() {
                if let Some(dd) = g.oracle.distance(s).filter(|&dd| dd > 0) {
                    near_all.0 += usize::from(dd <= 8);
                    near_all.1 += 1;
                }
            }
        }
        let (share, share_all) = (near as f64 / n as f64, near_all.0 as f64 / near_all.1 as f64);
        assert!(share > 2.0 * share_all, "near share {share} vs {share_all} among all states");
        let targets: std::collections::BTreeSet<Category> = draws.iter().map(|d| d.target).collect();
        assert!(targets.len() >= 2, "{targets:?}");
        let chosen: std::collections::BTreeSet<usize> = draws.iter().map(|d| d.action.index()).collect();
        assert!(chosen.len() >= 4, "{chosen:?}");

        // sample_house gives exactly these draws, with class-first maps of semantic_pyramid
        let s = sample_house(Kind::Planner, split, index, n, seed, &cfg).unwrap().into_planner().unwrap();
        s.validate().unwrap();
        let classes = num_classes();
        let mut cell_major = vec![0u8; 3 * 8 * 8 * classes];
        for (i, d) in draws.iter().enumerate().step_by(37) {
            assert_eq!(s.targets[i], d.target.class_id());
            assert_eq!(s.actions[i], d.action.index() as u8);
            semantic_pyramid_at(w.scene(), Pose::from(d.state), 8, &cfg.planner_extents_m, &mut cell_major);
            let maps = &s.maps[i * s.maps_per_sample()..(i + 1) * s.maps_per_sample()];
            for scale in 0..3 {
                for cell in 0..64 {
                    for c in 0..classes {
                        let want = cell_major[scale * 64 * classes + cell * classes + c];
                        assert_eq!(maps[(scale * classes + c) * 64 + cell], want);
                    }
                }
            }
        }
        assert!(s.maps.contains(&1));
    }

    #[test]
    fn doubling_bins_group_distances() {
        let rings: Vec<(u32, Vec<State>)> =
            [1, 2, 3, 4, 5, 8, 9, 16, 17, 40, 70].iter().map(|&d| (d, Vec::new())).collect();
        let ds = |r: &std::ops::Range<usize>| rings[r.clone()].iter().map(|x| x.0).collect::<Vec<_>>();
        let bins: Vec<Vec<u32>> = doubling_bins(&rings).iter().map(ds).collect();
        assert_eq!(bins, vec![vec![1, 2], vec![3, 4], vec![5, 8], vec![9, 16], vec![17], vec![40], vec![70]]);
        assert!(doubling_bins(&[]).is_empty());
    }

    #[test]
    fn draw_indices_uses_every_index_before_repeating() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let picks = draw_indices(&mut rng, 7, 17);
        assert_eq!(picks.len(), 17);
        for round in picks.chunks(7).take(2) {
            let mut r = round.to_vec();
            r.sort_unstable();
            assert_eq!(r, (0..7).collect::<Vec<_>>());
        }
        assert!(draw_indices(&mut rng, 0, 5).is_empty());
    }

    #[test]
    fn house_streams_differ_by_seed_kind_and_house() {
        let first = |kind, index, seed| house_rng(kind, Split::Train, index, seed).unwrap().random::<u64>();
        let base = first(Kind::Mapper, 0, 0);
        assert_eq!(base, first(Kind::Mapper, 0, 0));
        assert_ne!(base, first(Kind::Mapper, 1, 0));
        assert_ne!(base, first(Kind::Mapper, 0, 1));
        assert_ne!(base, first(Kind::Planner, 0, 0));
        assert_ne!(base, house_rng(Kind::Mapper, Split::Val, 0, 0).unwrap().random::<u64>());
    }
}
