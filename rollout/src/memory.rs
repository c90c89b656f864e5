//! The egocentric memory map (after Gupta et al. 2017, Cognitive Mapping and Planning): what the
//! agent has seen of the house so far, accumulated over its episode from its free-space maps
//! (ground truth or the mapper's prediction) and its exact pose changes, shown around it and
//! aligned with its heading, over a wider area than the 3.2 m map.
//!
//! Poses are navigation-grid cells (0.2 m) with four headings, so every pose change is a whole
//! number of cells and quarter turns, and the accumulation is exact. The memory is an allocentric
//! canvas of grid-sized cells whose corners sit on grid-cell centres, where the agent stands: the
//! free-space map, centred on the agent, covers whole canvas cells at every heading. Each step:
//! 1. the canvas cells under the free-space map take its values (a canvas cell holds the mean of
//!    the map cells inside it, or the value of the map cell it lies in; the newest view wins) and
//!    are marked seen;
//! 2. the canvas cell north-east of the agent (its corner at the agent) is marked visited;
//! 3. the memory plane is read out: `cells` x `cells` cells of `scale` x `scale` canvas cells,
//!    centred on the agent, row 0 ahead and column 0 to its left (the free-space map's
//!    convention), each holding the fraction of its canvas cells that are free and seen, seen, and
//!    visited: [`MEMORY_CHANNELS`] channels in that order.
//!
//! The canvas is [`CANVAS`] cells a side, centred on the episode's start; what lies farther away
//! (over 25 m) is neither stored nor shown.

use cogmap_models::nets::{MEMORY_CHANNELS, MemoryMap, PolicyConfig, PolicyVariant};
use cogmap_sim::nav::{CELL, HEADING_STEP, State};

use crate::obs::{ObsError, PlaneSpec};

/// Canvas cells per side.
pub const CANVAS: usize = 256;

/// The memory maps of a set of environment slots, for one policy's configuration.
#[derive(Clone, Debug)]
pub struct MemoryMaps {
    memory: MemoryMap,
    map_cells: usize,
    /// Per heading: for each canvas cell under the free-space map (offsets row-major over
    /// `window` x `window`), the map cells it averages (`samples` of them).
    lookup: [Vec<u32>; 4],
    samples: usize,
    /// Side of the free-space map in canvas cells.
    window: i32,
    /// Per heading: the canvas offset of each memory cell's lower-left canvas cell.
    blocks: [Vec<(i32, i32)>; 4],
    slots: Vec<Slot>,
}

#[derive(Clone, Debug, Default)]
struct Slot {
    episode: Option<u64>,
    origin: (i32, i32),
    free: Vec<u8>,
    seen: Vec<u8>,
    visited: Vec<u8>,
}

impl Slot {
    fn start(&mut self, episode: u64, agent: State) {
        let n = CANVAS * CANVAS;
        for layer in [&mut self.free, &mut self.seen, &mut self.visited] {
            layer.clear();
            layer.resize(n, 0);
        }
        let half = (CANVAS / 2) as i32;
        self.origin = (agent.x - half, agent.y - half);
        self.episode = Some(episode);
    }

    /// The canvas index of the cell whose lower-left corner is at `(x, y)` (grid-cell centres).
    fn index(&self, x: i32, y: i32) -> Option<usize> {
        let (u, v) = (x - self.origin.0, y - self.origin.1);
        let n = CANVAS as i32;
        ((0..n).contains(&u) && (0..n).contains(&v)).then(|| (v * n + u) as usize)
    }
}

impl MemoryMaps {
    /// The memory maps of `cfg`'s policy (`None` if it has no memory map), over free-space maps
    /// of `cfg.map_size` cells across `spec.map_extent` metres. The map must span an even number
    /// of grid cells, each a whole number of map cells or the reverse (3.2 m over 8, 16 or 32
    /// cells, say).
    pub fn new(cfg: &PolicyConfig, spec: &PlaneSpec) -> Result<Option<MemoryMaps>, ObsError> {
        let Some(memory) = cfg.memory else { return Ok(None) };
        if cfg.variant != PolicyVariant::Ours {
            return Err(ObsError::Config("only the `ours` variant has a memory map".into()));
        }
        if memory.cells == 0 || !memory.cells.is_multiple_of(2) || memory.scale == 0 {
            return Err(ObsError::Config(format!(
                "a memory map needs an even number of cells and a positive scale, not {} and {}",
                memory.cells, memory.scale
            )));
        }
        let m = cfg.map_size;
        let grid = f64::from(spec.map_extent) / f64::from(CELL);
        let w = grid.round() as usize;
        let fits = w > 0 && m > 0 && (m.is_multiple_of(w) || w.is_multiple_of(m));
        if (grid - w as f64).abs() > 1e-3 || !w.is_multiple_of(2) || !fits {
            return Err(ObsError::Config(format!(
                "a memory map needs a free-space map over an even number of {CELL} m cells, each a whole number of \
                 its {m} cells or the reverse; {} m is not",
                spec.map_extent
            )));
        }
        let r = (m / w).max(1);
        let lookup = std::array::from_fn(|h| map_lookup(h, m, w, r));
        let blocks = std::array::from_fn(|h| memory_blocks(h, memory));
        Ok(Some(MemoryMaps {
            memory,
            map_cells: m,
            lookup,
            samples: r * r,
            window: w as i32,
            blocks,
            slots: Vec::new(),
        }))
    }

    /// Forgets slot `slot`'s episode: its next observation starts a new memory.
    pub fn reset(&mut self, slot: usize) {
        if let Some(s) = self.slots.get_mut(slot) {
            s.episode = None;
        }
    }

    /// Forgets every slot's episode.
    pub fn reset_all(&mut self) {
        self.slots.iter_mut().for_each(|s| s.episode = None);
    }

    /// Adds the observation `planes` (the policy's ground-truth or predicted planes without the
    /// memory, free-space map first) of the agent at `agent` in episode `episode` of slot `slot`
    /// to that slot's memory, starting afresh when the episode differs from the slot's last, and
    /// appends the memory plane to `planes`.
    pub fn observe(
        &mut self,
        slot: usize,
        episode: u64,
        agent: State,
        planes: &mut Vec<Vec<f32>>,
    ) -> Result<(), ObsError> {
        let cells = self.map_cells * self.map_cells;
        match planes.first() {
            Some(map) if planes.len() == 2 && map.len() == cells => {}
            _ => {
                return Err(ObsError::Config(format!(
                    "the memory map takes 2 planes, a {cells}-cell free-space map first; got {:?}",
                    planes.iter().map(Vec::len).collect::<Vec<_>>()
                )));
            }
        }
        if self.slots.len() <= slot {
            self.slots.resize_with(slot + 1, Slot::default);
        }
        let h = usize::from(agent.heading % 4);
        let s = &mut self.slots[slot];
        if s.episode != Some(episode) {
            s.start(episode, agent);
        }
        let map = &planes[0];
        let half = self.window / 2;
        let lookup = &self.lookup[h];
        let mut k = 0;
        for dy in -half..half {
            for dx in -half..half {
                let samples = &lookup[k..k + self.samples];
                k += self.samples;
                if let Some(i) = s.index(agent.x + dx, agent.y + dy) {
                    let sum: f32 = samples.iter().map(|&c| map[c as usize]).sum();
                    s.free[i] = (sum / self.samples as f32 * 255.0).round().clamp(0.0, 255.0) as u8;
                    s.seen[i] = 1;
                }
            }
        }
        if let Some(i) = s.index(agent.x, agent.y) {
            s.visited[i] = 1;
        }
        planes.push(read_out(s, agent, &self.blocks[h], self.memory));
        Ok(())
    }
}

/// The memory plane of `slot` around `agent`: per memory cell, sums over the rows of its block
/// clipped to the canvas (free space is only ever written where seen, so its sum needs no mask).
fn read_out(slot: &Slot, agent: State, blocks: &[(i32, i32)], memory: MemoryMap) -> Vec<f32> {
    let n = memory.cells * memory.cells;
    let k = memory.scale as i32;
    let side = CANVAS as i32;
    let mut out = vec![0f32; MEMORY_CHANNELS * n];
    let area = (k * k) as f32;
    let sum = |layer: &[u8], r: std::ops::Range<usize>| layer[r].iter().map(|&x| u32::from(x)).sum::<u32>();
    for (c, &(bx, by)) in blocks.iter().enumerate() {
        let (u, v) = (agent.x + bx - slot.origin.0, agent.y + by - slot.origin.1);
        let (u0, u1) = (u.clamp(0, side), (u + k).clamp(0, side));
        let (v0, v1) = (v.clamp(0, side), (v + k).clamp(0, side));
        let (mut free, mut seen, mut visited) = (0u32, 0u32, 0u32);
        for row in v0..v1 {
            let start = (row * side) as usize;
            let r = start + u0 as usize..start + u1 as usize;
            free += sum(&slot.free, r.clone());
            seen += sum(&slot.seen, r.clone());
            visited += sum(&slot.visited, r);
        }
        out[c] = free as f32 / (255.0 * area);
        out[n + c] = seen as f32 / area;
        out[2 * n + c] = visited as f32 / area;
    }
    out
}

/// The agent's forward and right unit steps at heading `h`.
fn axes(h: usize) -> ((i32, i32), (i32, i32)) {
    (HEADING_STEP[h % 4], HEADING_STEP[(h + 3) % 4])
}

/// For heading `h`, the `r * r` map cells (of an `m`-cell map spanning `w` grid cells) inside each
/// canvas cell of the `w` x `w` window around the agent, offsets row-major from (-w/2, -w/2).
fn map_lookup(h: usize, m: usize, w: usize, r: usize) -> Vec<u32> {
    let ((fx, fy), (rx, ry)) = axes(h);
    let half = (w / 2) as i32;
    let per = m as f64 / w as f64;
    let mut out = Vec::with_capacity(w * w * r * r);
    for dy in -half..half {
        for dx in -half..half {
            for b in 0..r {
                for a in 0..r {
                    // A sample point inside the canvas cell, in grid cells from the agent.
                    let px = f64::from(dx) + (a as f64 + 0.5) / r as f64;
                    let py = f64::from(dy) + (b as f64 + 0.5) / r as f64;
                    let ahead = px * f64::from(fx) + py * f64::from(fy);
                    let side = px * f64::from(rx) + py * f64::from(ry);
                    let i = (m as f64 / 2.0 - ahead * per).floor() as usize;
                    let j = (m as f64 / 2.0 + side * per).floor() as usize;
                    out.push((i.min(m - 1) * m + j.min(m - 1)) as u32);
                }
            }
        }
    }
    out
}

/// For heading `h`, the canvas offset of the lower-left canvas cell of each memory cell (row 0
/// ahead, column 0 left).
fn memory_blocks(h: usize, memory: MemoryMap) -> Vec<(i32, i32)> {
    let ((fx, fy), (rx, ry)) = axes(h);
    let (c, k) = (memory.cells as i32, memory.scale as i32);
    let mut out = Vec::with_capacity(memory.cells * memory.cells);
    for i in 0..c {
        for j in 0..c {
            let aheads = [(c / 2 - i - 1) * k, (c / 2 - i) * k];
            let sides = [(j - c / 2) * k, (j - c / 2 + 1) * k];
            let corners = aheads.iter().flat_map(|&a| sides.iter().map(move |&s| (a * fx + s * rx, a * fy + s * ry)));
            let (mut bx, mut by) = (i32::MAX, i32::MAX);
            for (x, y) in corners {
                bx = bx.min(x);
                by = by.min(y);
            }
            out.push((bx, by));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::obs::ground_truth;
    use cogmap_sim::episode::{Env, EpisodeConfig, World};
    use cogmap_sim::nav::Action;
    use cogmap_sim::procgen::{Split, generate_split};
    use cogmap_sim::render::{Camera, Pose};
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use std::collections::{BTreeSet, HashMap};
    use std::sync::Arc;

    fn env(seed: u64) -> Env {
        let world = Arc::new(World::new(generate_split(Split::Val, 0).unwrap()).unwrap());
        let camera = Camera { width: 16, height: 16, ..Camera::default() };
        Env::new(world, camera, EpisodeConfig { max_steps: 1000, ..EpisodeConfig::default() }, seed).unwrap()
    }

    fn config(map_size: usize, cells: usize, scale: usize) -> PolicyConfig {
        PolicyConfig { map_size, memory: Some(MemoryMap { cells, scale }), ..PolicyConfig::tiny(PolicyVariant::Ours) }
    }

    /// The world key (in 0.2 m units) of the point `ahead` and `side` metres from `pose`.
    fn key(pose: Pose, ahead: f32, side: f32) -> (i32, i32) {
        let (f, r) = pose.axes();
        let x = pose.x + ahead * f[0] + side * r[0];
        let y = pose.y + ahead * f[1] + side * r[1];
        ((x / CELL).round() as i32, (y / CELL).round() as i32)
    }

    /// At scale 1, along a random walk that faces every heading, the memory is what an independent
    /// world-frame record of every free-space map seen so far holds (metric cell centres, the
    /// newest view winning), nothing else is seen, and the visited cells are the walk's.
    #[test]
    fn the_memory_is_the_record_of_every_map_seen() {
        let (c, m) = (64, 16);
        let cfg = config(m, c, 1);
        let spec = PlaneSpec::default();
        let mut maps = MemoryMaps::new(&cfg, &spec).unwrap().unwrap();
        let mut e = env(3);
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut record = HashMap::new();
        let mut visited = BTreeSet::new();
        let mut headings = BTreeSet::new();
        let cs = spec.map_extent / m as f32;
        for _ in 0..150 {
            let agent = e.state();
            let pose = Pose::from(agent);
            headings.insert(agent.heading);
            // The canvas cell north-east of the agent: its centre 0.1 m east and north.
            visited.insert((agent.x + 1, agent.y + 1));
            let mut planes = ground_truth(&e, &cfg, &spec).unwrap();
            for (cell, &v) in planes[0].iter().enumerate() {
                let (i, j) = ((cell / m) as f32, (cell % m) as f32);
                let half = m as f32 / 2.0;
                record.insert(key(pose, (half - i - 0.5) * cs, (j + 0.5 - half) * cs), v);
            }
            maps.observe(0, e.episode(), agent, &mut planes).unwrap();
            let memory = &planes[2];
            assert_eq!(memory.len(), MEMORY_CHANNELS * c * c);
            let n = c * c;
            for cell in 0..n {
                let (i, j) = ((cell / c) as f32, (cell % c) as f32);
                let half = c as f32 / 2.0;
                let k = key(pose, (half - i - 0.5) * CELL, (j + 0.5 - half) * CELL);
                let (free, seen, was) = (memory[cell], memory[n + cell], memory[2 * n + cell]);
                match record.get(&k) {
                    Some(&v) => assert_eq!((free, seen), (v, 1.0), "cell {cell} at {k:?}"),
                    None => assert_eq!((free, seen), (0.0, 0.0), "cell {cell} at {k:?}"),
                }
                assert_eq!(was, f32::from(u8::from(visited.contains(&k))), "visited, cell {cell} at {k:?}");
            }
            e.step(Action::from_index(rng.random_range(0..6)).unwrap());
            if e.done() {
                break;
            }
        }
        assert_eq!(headings.len(), 4, "the walk faced every heading");
        assert!(visited.len() > 10 && record.values().any(|&v| v == 0.0) && record.values().any(|&v| v == 1.0));
    }

    /// Coarser cells average; a new episode id starts afresh, the same one accumulates.
    #[test]
    fn scale_averages_and_episodes_start_afresh() {
        let cfg = config(16, 8, 4);
        let spec = PlaneSpec::default();
        let mut maps = MemoryMaps::new(&cfg, &spec).unwrap().unwrap();
        let agent = State { x: 40, y: 40, heading: 1 };
        let all_free = || vec![vec![1.0; 256], vec![0.0; 256]];
        let mut planes = all_free();
        maps.observe(3, 7, agent, &mut planes).unwrap();
        let n = 64;
        let seen = &planes[2][n..2 * n];
        // The 16 x 16 window is the 4 x 4 middle memory cells (of 4 x 4 canvas cells each).
        for (cell, &s) in seen.iter().enumerate() {
            let (i, j) = (cell / 8, cell % 8);
            let inner = (2..6).contains(&i) && (2..6).contains(&j);
            assert_eq!(s, if inner { 1.0 } else { 0.0 });
        }
        assert_eq!(planes[2][..n], planes[2][n..2 * n], "all free where seen");
        assert_eq!(planes[2][2 * n..].iter().sum::<f32>(), 1.0 / 16.0, "one visited cell of 16");
        // Moving 8 cells ahead in the same episode keeps the first window, now behind.
        let ahead = State { y: 48, ..agent };
        let mut planes = all_free();
        maps.observe(3, 7, ahead, &mut planes).unwrap();
        let seen_now: f32 = planes[2][n..2 * n].iter().sum();
        assert_eq!(seen_now, 16.0 + 8.0, "the new window and the half of the old one not under it");
        let mut planes = all_free();
        maps.observe(3, 8, ahead, &mut planes).unwrap();
        assert_eq!(planes[2][n..2 * n].iter().sum::<f32>(), 16.0, "a new episode");
        maps.reset(3);
        let mut again = all_free();
        maps.observe(3, 8, ahead, &mut again).unwrap();
        assert_eq!(again, planes, "reset forgets the episode");
    }

    /// A 32-cell map (0.1 m cells) averages 2 x 2 of its cells per canvas cell.
    #[test]
    fn finer_maps_average_into_canvas_cells() {
        let cfg = config(32, 16, 1);
        let mut maps = MemoryMaps::new(&cfg, &PlaneSpec::default()).unwrap().unwrap();
        // Left half of the map free, right half occupied: at heading 0 (facing +x) the left is +y.
        let map: Vec<f32> = (0..32 * 32).map(|c| f32::from(u8::from(c % 32 < 16))).collect();
        let mut planes = vec![map, vec![0.0; 256]];
        maps.observe(0, 0, State { x: 50, y: 50, heading: 0 }, &mut planes).unwrap();
        let free = &planes[2][..256];
        for (cell, &f) in free.iter().enumerate() {
            let (i, j) = (cell / 16, cell % 16);
            assert_eq!(f, f32::from(u8::from(j < 8 && (0..16).contains(&i))), "cell {i}, {j}");
        }
    }

    #[test]
    fn refusals() {
        let spec = PlaneSpec::default();
        assert!(MemoryMaps::new(&PolicyConfig::tiny(PolicyVariant::Ours), &spec).unwrap().is_none());
        assert!(MemoryMaps::new(&config(16, 7, 2), &spec).is_err(), "odd cells");
        assert!(MemoryMaps::new(&config(16, 8, 0), &spec).is_err(), "zero scale");
        assert!(MemoryMaps::new(&config(12, 8, 2), &spec).is_err(), "12 cells over 16 grid cells");
        let odd = PlaneSpec { map_extent: 3.0, ..spec };
        assert!(MemoryMaps::new(&config(15, 8, 2), &odd).is_err(), "15 grid cells");
        let aop =
            PolicyConfig { memory: Some(MemoryMap { cells: 8, scale: 2 }), ..PolicyConfig::tiny(PolicyVariant::Aop) };
        assert!(MemoryMaps::new(&aop, &spec).is_err());
        let mut maps = MemoryMaps::new(&config(16, 8, 2), &spec).unwrap().unwrap();
        let agent = State { x: 0, y: 0, heading: 0 };
        assert!(maps.observe(0, 0, agent, &mut vec![vec![0.0; 255], vec![0.0; 256]]).is_err());
        assert!(maps.observe(0, 0, agent, &mut vec![vec![0.0; 256]]).is_err());
        // Far off the canvas nothing is stored, and nothing panics.
        let mut planes = vec![vec![1.0; 256], vec![0.0; 256]];
        maps.observe(0, 0, agent, &mut planes).unwrap();
        let mut planes = vec![vec![1.0; 256], vec![0.0; 256]];
        maps.observe(0, 0, State { x: 1000, y: -1000, heading: 2 }, &mut planes).unwrap();
        assert!(planes[2].iter().all(|&v| v == 0.0));
    }
}
