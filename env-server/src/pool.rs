//! The transport-neutral environment pool: many environments, created, stepped, reset and closed in
//! batches, rendered in parallel. Both transports (gRPC and iceoryx2) serve the same `Arc<EnvPool>`.
//!
//! Locking: the id map is a `RwLock` taken only to look slots up, insert or remove them; each
//! environment sits behind its own `Mutex`, so two transports can step different environments at
//! the same time. Every batch is validated completely before any environment moves, so a bad batch
//! changes nothing.

use std::collections::{BTreeMap, BTreeSet};
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::{Duration, Instant};

use rayon::prelude::*;

use cogmap_sim::category::{Category, num_classes};
use cogmap_sim::episode::{Env, EnvError, EpisodeConfig, StepResult, World};
use cogmap_sim::house::House;
use cogmap_sim::nav::{Action, State};
use cogmap_sim::procgen::{Split, generate, generate_split};
use cogmap_sim::render::{Camera, Frame, Pose};
use cogmap_sim::topdown::{MapSpec, SEMANTIC_SCALES, free_space_map, semantic_map};

/// Which house an environment plays in.
#[derive(Clone, Debug, PartialEq)]
pub enum HouseSource {
    /// A house of a named split by index.
    Split {
        /// The split.
        split: Split,
        /// The index within the split.
        index: u64,
    },
    /// A house generated from an explicit seed.
    Seed(u64),
    /// A house given as JSON (the format of `cogmap render`'s house.json).
    Json(String),
}

/// Default side of the free-space map in metres.
pub const DEFAULT_MAP_EXTENT: f32 = 3.2;
/// Largest accepted `ObsSpec::map_size` (cells per side).
pub const MAX_MAP_SIZE: usize = 256;

/// What each observation carries.
#[derive(Clone, Debug, PartialEq)]
pub struct ObsSpec {
    /// View width in pixels.
    pub width: usize,
    /// View height in pixels.
    pub height: usize,
    /// 4 views x H x W x 3 bytes.
    pub rgb: bool,
    /// 4 views x H x W metres.
    pub depth: bool,
    /// 4 views x H x W class ids.
    pub semantic: bool,
    /// Egocentric top-down occupancy, `map_size^2` bytes (1 occupied).
    pub free_space_map: bool,
    /// 3 scales (`SEMANTIC_SCALES`) x `map_size^2` x `num_classes()` multi-hot bytes.
    pub semantic_maps: bool,
    /// Front-view target attention mask, H x W bytes (0/1).
    pub target_mask: bool,
    /// Cells per side of the top-down maps.
    pub map_size: usize,
    /// Side of the free-space map in metres (the semantic maps use `SEMANTIC_SCALES`).
    pub map_extent: f32,
}

impl Default for ObsSpec {
    fn default() -> Self {
        ObsSpec {
            width: 64,
            height: 64,
            rgb: true,
            depth: false,
            semantic: false,
            free_space_map: false,
            semantic_maps: false,
            target_mask: false,
            map_size: 32,
            map_extent: DEFAULT_MAP_EXTENT,
        }
    }
}

impl ObsSpec {
    /// Payload bytes of one observation with this spec (depth counted at 4 bytes a value), so
    /// that a transport can refuse a batch whose answer would exceed its message limit.
    pub fn observation_bytes(&self) -> usize {
        let view = self.width.saturating_mul(self.height);
        let per_view = 3 * usize::from(self.rgb) + 4 * usize::from(self.depth) + usize::from(self.semantic);
        let cells = self.map_size.saturating_mul(self.map_size);
        view.saturating_mul(4 * per_view + usize::from(self.target_mask))
            .saturating_add(cells * usize::from(self.free_space_map))
            .saturating_add(
                cells.saturating_mul(SEMANTIC_SCALES.len() * num_classes()) * usize::from(self.semantic_maps),
            )
    }
}

/// One environment's observation after a create, step or reset.
///
/// After a step that ended an episode, `reward`, `done`, `success` and `collision` describe that
/// step, while every other field (episode, step, target, oracle distances, agent, views, maps)
/// describes the start of the new episode the environment was reset into.
#[derive(Clone, Debug, PartialEq)]
pub struct Observation {
    /// The environment.
    pub env_id: u64,
    /// Episode counter of the environment.
    pub episode: u64,
    /// Steps taken in this episode.
    pub step: u32,
    /// Reward of the step.
    pub reward: f32,
    /// The step ended the episode (the views already show the next episode's start).
    pub done: bool,
    /// The step reached a goal.
    pub success: bool,
    /// The step's move was blocked.
    pub collision: bool,
    /// The episode's target category.
    pub target: Category,
    /// Target pixels in the front view.
    pub target_pixels: u32,
    /// Oracle distance from this state to the nearest goal state.
    pub min_steps: u32,
    /// Oracle distance from this episode's start.
    pub episode_min_steps: u32,
    /// The agent's state.
    pub agent: State,
    /// View width.
    pub width: u32,
    /// View height.
    pub height: u32,
    /// RGB of the 4 views (front, right, back, left), empty unless asked for.
    pub rgb: Vec<u8>,
    /// Depth of the 4 views in metres, empty unless asked for.
    pub depth: Vec<f32>,
    /// Class ids of the 4 views, empty unless asked for.
    pub semantic: Vec<u8>,
    /// Free-space map, empty unless asked for.
    pub free_space_map: Vec<u8>,
    /// Semantic maps at the 3 scales, empty unless asked for.
    pub semantic_maps: Vec<u8>,
    /// Front-view target mask, empty unless asked for.
    pub target_mask: Vec<u8>,
    /// Cells per side of the maps.
    pub map_size: u32,
}

/// Why the pool refused a request.
#[derive(Debug, thiserror::Error)]
pub enum PoolError {
    /// No environment has this id (never created, or closed).
    #[error("unknown environment id {0}")]
    NotFound(u64),
    /// The request is malformed (the message says how).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// The request would exceed a server limit.
    #[error("resource exhausted: {0}")]
    ResourceExhausted(String),
    /// The simulator failed on a valid request.
    #[error("environment error: {0}")]
    Env(#[from] EnvError),
}

/// Limits of a pool.
#[derive(Clone, Debug, PartialEq)]
pub struct PoolConfig {
    /// Most environments alive at once.
    pub max_envs: usize,
    /// Most environments in one create, step or reset batch.
    pub max_batch: usize,
    /// Largest `width * height` of a view.
    pub max_pixels_per_view: usize,
    /// Compiled houses kept for reuse (least recently used ones are dropped first).
    pub world_cache: usize,
}

impl Default for PoolConfig {
    fn default() -> Self {
        PoolConfig { max_envs: 256, max_batch: 256, max_pixels_per_view: 512 * 512, world_cache: 64 }
    }
}

/// A world-cache key: how a house was asked for.
#[derive(Clone, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum HouseKey {
    Split(String, u64),
    Seed(u64),
    Json(String),
}

impl HouseKey {
    fn of(source: &HouseSource) -> HouseKey {
        match source {
            HouseSource::Split { split, index } => HouseKey::Split(format!("{split:?}"), *index),
            HouseSource::Seed(s) => HouseKey::Seed(*s),
            HouseSource::Json(text) => HouseKey::Json(text.clone()),
        }
    }
}

struct CacheEntry {
    key: HouseKey,
    world: Arc<World>,
    used: u64,
}

struct SlotInner {
    env: Env,
    spec: ObsSpec,
    frames: Box<[Frame; 4]>,
}

struct Slot {
    owner: u64,
    /// Milliseconds since the pool's epoch at the last create, step or reset.
    last_used: AtomicU64,
    inner: Mutex<SlotInner>,
}

impl Slot {
    fn lock(&self) -> MutexGuard<'_, SlotInner> {
        // A panic inside the simulator poisons the lock; the slot's data is still plain values.
        self.inner.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// Many environments behind one lock map; `Send + Sync`, shared by the transports as `Arc<EnvPool>`.
pub struct EnvPool {
    config: PoolConfig,
    slots: RwLock<BTreeMap<u64, Arc<Slot>>>,
    /// Environments alive plus those being created (the `max_envs` budget).
    reserved: AtomicUsize,
    next_id: AtomicU64,
    next_owner: AtomicU64,
    worlds: Mutex<Vec<CacheEntry>>,
    cache_tick: AtomicU64,
    epoch: Instant,
}

impl std::fmt::Debug for EnvPool {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("EnvPool").field("config", &self.config).field("active", &self.active()).finish()
    }
}

/// The seed of environment `i` of a create call seeded with `seed` (its SplitMix64 stream `i`).
pub fn env_seed(seed: u64, i: u64) -> u64 {
    cogmap_sim::seed::stream(seed, i)
}

fn build_world(source: &HouseSource) -> Result<World, String> {
    let house = match source {
        HouseSource::Split { split, index } => generate_split(*split, *index).map_err(|e| e.to_string())?,
        HouseSource::Seed(s) => generate(*s),
        HouseSource::Json(text) => House::from_json(text).map_err(|e| e.to_string())?,
    };
    World::new(house).map_err(|e| e.to_string())
}

fn observe(env_id: u64, inner: &mut SlotInner, result: Option<StepResult>) -> Observation {
    let SlotInner { env, spec, frames } = inner;
    let need_views = spec.rgb || spec.depth || spec.semantic || spec.target_mask;
    if need_views {
        env.render_views(frames);
    }
    let target = env.target();
    let state = env.state();
    let mut obs = Observation {
        env_id,
        episode: env.episode(),
        step: env.steps(),
        reward: result.map_or(0.0, |r| r.reward),
        done: result.is_some_and(|r| r.done),
        success: result.is_some_and(|r| r.success),
        collision: result.is_some_and(|r| r.collision),
        target,
        target_pixels: env.target_pixels(),
        min_steps: env.min_steps(),
        episode_min_steps: env.episode_min_steps(),
        agent: state,
        width: spec.width as u32,
        height: spec.height as u32,
        rgb: Vec::new(),
        depth: Vec::new(),
        semantic: Vec::new(),
        free_space_map: Vec::new(),
        semantic_maps: Vec::new(),
        target_mask: Vec::new(),
        map_size: spec.map_size as u32,
    };
    if spec.rgb {
        obs.rgb = frames.iter().flat_map(|f| f.rgb.iter().copied()).collect();
    }
    if spec.depth {
        obs.depth = frames.iter().flat_map(|f| f.depth.iter().copied()).collect();
    }
    if spec.semantic {
        obs.semantic = frames.iter().flat_map(|f| f.semantic.iter().copied()).collect();
    }
    if spec.target_mask {
        let class = target.class_id();
        obs.target_mask = frames[0].semantic.iter().map(|&c| u8::from(c == class)).collect();
    }
    let cells = spec.map_size;
    let pose = Pose::from(state);
    let scene = env.renderer().scene();
    if spec.free_space_map {
        obs.free_space_map = vec![0; cells * cells];
        free_space_map(scene, pose, MapSpec { extent: spec.map_extent, cells }, &mut obs.free_space_map);
    }
    if spec.semantic_maps {
        let per = cells * cells * num_classes();
        obs.semantic_maps = vec![0; per * SEMANTIC_SCALES.len()];
        for (k, &extent) in SEMANTIC_SCALES.iter().enumerate() {
            semantic_map(scene, pose, MapSpec { extent, cells }, &mut obs.semantic_maps[k * per..(k + 1) * per]);
        }
    }
    obs
}

impl EnvPool {
    /// An empty pool with these limits.
    pub fn new(config: PoolConfig) -> EnvPool {
        EnvPool {
            config,
            slots: RwLock::new(BTreeMap::new()),
            reserved: AtomicUsize::new(0),
            next_id: AtomicU64::new(1),
            next_owner: AtomicU64::new(1),
            worlds: Mutex::new(Vec::new()),
            cache_tick: AtomicU64::new(0),
            epoch: Instant::now(),
        }
    }

    /// The pool's limits.
    pub fn config(&self) -> &PoolConfig {
        &self.config
    }

    /// Environments alive now.
    pub fn active(&self) -> usize {
        self.read_slots().len()
    }

    /// A fresh owner (session) id; environments are created for an owner and can be freed together.
    pub fn new_owner(&self) -> u64 {
        self.next_owner.fetch_add(1, Ordering::Relaxed)
    }

    fn read_slots(&self) -> std::sync::RwLockReadGuard<'_, BTreeMap<u64, Arc<Slot>>> {
        self.slots.read().unwrap_or_else(|e| e.into_inner())
    }

    fn write_slots(&self) -> std::sync::RwLockWriteGuard<'_, BTreeMap<u64, Arc<Slot>>> {
        self.slots.write().unwrap_or_else(|e| e.into_inner())
    }

    fn now_ms(&self) -> u64 {
        self.epoch.elapsed().as_millis() as u64
    }

    /// Checks an observation spec against the pool's limits (what `create` checks first).
    pub fn validate_spec(&self, spec: &ObsSpec) -> Result<(), PoolError> {
        let bad = |m: String| Err(PoolError::InvalidArgument(m));
        if spec.width == 0 || spec.height == 0 {
            return bad(format!("view size {}x{} must be at least 1x1", spec.width, spec.height));
        }
        let pixels = spec.width.saturating_mul(spec.height);
        if pixels > self.config.max_pixels_per_view {
            return bad(format!(
                "view size {}x{} has {pixels} pixels, more than the server's limit of {}",
                spec.width, spec.height, self.config.max_pixels_per_view
            ));
        }
        if spec.map_size == 0 || spec.map_size > MAX_MAP_SIZE {
            return bad(format!("map_size {} must be in 1..={MAX_MAP_SIZE}", spec.map_size));
        }
        if !(spec.map_extent.is_finite() && spec.map_extent > 0.0) {
            return bad(format!("map_extent {} must be a positive number of metres", spec.map_extent));
        }
        Ok(())
    }

    fn check_batch(&self, n: usize, what: &str) -> Result<(), PoolError> {
        if n == 0 {
            return Err(PoolError::InvalidArgument(format!("{what}: the batch is empty")));
        }
        if n > self.config.max_batch {
            return Err(PoolError::InvalidArgument(format!(
                "{what}: a batch of {n} environments exceeds the server's limit of {}",
                self.config.max_batch
            )));
        }
        Ok(())
    }

    /// Looks up every id (unique, all present) before anything is touched.
    fn lookup(&self, ids: &[u64], what: &str) -> Result<Vec<Arc<Slot>>, PoolError> {
        self.check_batch(ids.len(), what)?;
        let mut seen = BTreeSet::new();
        for &id in ids {
            if !seen.insert(id) {
                return Err(PoolError::InvalidArgument(format!("{what}: environment id {id} appears twice")));
            }
        }
        let slots = self.read_slots();
        ids.iter().map(|id| slots.get(id).cloned().ok_or(PoolError::NotFound(*id))).collect()
    }

    /// The compiled worlds of `sources`, from the cache or built in parallel.
    fn worlds_for(&self, sources: &[HouseSource]) -> Result<Vec<Arc<World>>, PoolError> {
        let keys: Vec<HouseKey> = sources.iter().map(HouseKey::of).collect();
        let mut found: BTreeMap<HouseKey, Arc<World>> = BTreeMap::new();
        {
            let mut cache = self.worlds.lock().unwrap_or_else(|e| e.into_inner());
            for entry in cache.iter_mut() {
                if keys.contains(&entry.key) {
                    entry.used = self.cache_tick.fetch_add(1, Ordering::Relaxed);
                    found.insert(entry.key.clone(), entry.world.clone());
                }
            }
        }
        // first source index of every key not in the cache, in request order
        let mut missing: Vec<usize> = Vec::new();
        let mut queued = BTreeSet::new();
        for (i, key) in keys.iter().enumerate() {
            if !found.contains_key(key) && queued.insert(key.clone()) {
                missing.push(i);
            }
        }
        let built: Vec<(usize, Result<World, String>)> =
            missing.par_iter().map(|&i| (i, build_world(&sources[i]))).collect();
        let mut fresh = Vec::new();
        for (i, result) in built {
            let world = Arc::new(result.map_err(|e| PoolError::InvalidArgument(format!("house {i}: {e}")))?);
            found.insert(keys[i].clone(), world.clone());
            fresh.push((keys[i].clone(), world));
        }
        if self.config.world_cache > 0 && !fresh.is_empty() {
            let mut cache = self.worlds.lock().unwrap_or_else(|e| e.into_inner());
            for (key, world) in fresh {
                if cache.iter().all(|e| e.key != key) {
                    let used = self.cache_tick.fetch_add(1, Ordering::Relaxed);
                    cache.push(CacheEntry { key, world, used });
                }
            }
            while cache.len() > self.config.world_cache {
                if let Some(oldest) = cache.iter().enumerate().min_by_key(|(_, e)| e.used).map(|(i, _)| i) {
                    cache.swap_remove(oldest);
                }
            }
        }
        keys.iter()
            .map(|k| found.get(k).cloned().ok_or_else(|| PoolError::InvalidArgument("house lookup failed".into())))
            .collect()
    }

    fn reserve(&self, n: usize) -> Result<(), PoolError> {
        let max = self.config.max_envs;
        self.reserved
            .fetch_update(Ordering::AcqRel, Ordering::Acquire, |r| r.checked_add(n).filter(|&t| t <= max))
            .map(|_| ())
            .map_err(|r| {
                PoolError::ResourceExhausted(format!(
                    "creating {n} environments would exceed the server's limit of {max} ({r} in use)"
                ))
            })
    }

    fn release(&self, n: usize) {
        let _ = self.reserved.fetch_update(Ordering::AcqRel, Ordering::Acquire, |r| Some(r.saturating_sub(n)));
    }

    /// Creates one environment per house for `owner` and returns their first observations.
    ///
    /// Everything is validated first (batch size, view and map sizes, the `max_envs` budget:
    /// `ResourceExhausted`); houses are compiled once and shared (and cached across calls);
    /// environment `i` is seeded with `env_seed(seed, i)`; creation runs in parallel.
    pub fn create(
        &self,
        owner: u64,
        houses: Vec<HouseSource>,
        spec: ObsSpec,
        episode: EpisodeConfig,
        seed: u64,
    ) -> Result<Vec<Observation>, PoolError> {
        self.check_batch(houses.len(), "create")?;
        self.validate_spec(&spec)?;
        self.reserve(houses.len())?;
        let result = self.create_reserved(owner, &houses, &spec, &episode, seed);
        if result.is_err() {
            self.release(houses.len());
        }
        result
    }

    fn create_reserved(
        &self,
        owner: u64,
        houses: &[HouseSource],
        spec: &ObsSpec,
        episode: &EpisodeConfig,
        seed: u64,
    ) -> Result<Vec<Observation>, PoolError> {
        let worlds = self.worlds_for(houses)?;
        let camera = Camera { width: spec.width, height: spec.height, ..Camera::default() };
        let now = self.now_ms();
        let made: Vec<(Slot, Observation)> = worlds
            .into_par_iter()
            .enumerate()
            .map(|(i, world)| {
                let env = Env::new(world, camera, episode.clone(), env_seed(seed, i as u64))
                    .map_err(|e| PoolError::InvalidArgument(format!("house {i}: {e}")))?;
                let frames = Box::new(std::array::from_fn(|_| Frame::new(spec.width, spec.height)));
                let mut inner = SlotInner { env, spec: spec.clone(), frames };
                let obs = observe(0, &mut inner, None);
                Ok((Slot { owner, last_used: AtomicU64::new(now), inner: Mutex::new(inner) }, obs))
            })
            .collect::<Result<_, PoolError>>()?;
        let mut slots = self.write_slots();
        Ok(made
            .into_iter()
            .map(|(slot, mut obs)| {
                let id = self.next_id.fetch_add(1, Ordering::Relaxed);
                obs.env_id = id;
                slots.insert(id, Arc::new(slot));
                obs
            })
            .collect())
    }

    /// Steps a batch: `actions[k]` (0..6, see `Action`) in environment `ids[k]`, in parallel.
    ///
    /// Mismatched lengths, an empty or oversized batch, a repeated id or an action out of range
    /// give `InvalidArgument`, an unknown id `NotFound`; all checks come before any environment
    /// moves. An environment whose episode ended is reset at once; see `Observation` for what the
    /// returned observation then describes.
    pub fn step(&self, ids: &[u64], actions: &[u32]) -> Result<Vec<Observation>, PoolError> {
        if ids.len() != actions.len() {
            return Err(PoolError::InvalidArgument(format!(
                "step: {} environment ids but {} actions",
                ids.len(),
                actions.len()
            )));
        }
        let moves: Vec<Action> = actions
            .iter()
            .enumerate()
            .map(|(k, &a)| {
                Action::from_index(a).ok_or_else(|| {
                    PoolError::InvalidArgument(format!("step: action {a} at position {k} is out of range 0..6"))
                })
            })
            .collect::<Result<_, _>>()?;
        let slots = self.lookup(ids, "step")?;
        let now = self.now_ms();
        slots
            .par_iter()
            .zip(ids.par_iter())
            .zip(moves.par_iter())
            .map(|((slot, &id), &action)| {
                slot.last_used.store(now, Ordering::Relaxed);
                let mut inner = slot.lock();
                let result = inner.env.step(action);
                if result.done {
                    inner.env.reset()?;
                }
                Ok(observe(id, &mut inner, Some(result)))
            })
            .collect()
    }

    /// Starts a new episode in each environment and returns the first observations.
    pub fn reset(&self, ids: &[u64]) -> Result<Vec<Observation>, PoolError> {
        let slots = self.lookup(ids, "reset")?;
        let now = self.now_ms();
        slots
            .par_iter()
            .zip(ids.par_iter())
            .map(|(slot, &id)| {
                slot.last_used.store(now, Ordering::Relaxed);
                let mut inner = slot.lock();
                inner.env.reset()?;
                Ok(observe(id, &mut inner, None))
            })
            .collect()
    }

    fn remove_where(&self, keep: impl Fn(u64, &Slot) -> bool) -> usize {
        let removed = {
            let mut slots = self.write_slots();
            let before = slots.len();
            slots.retain(|&id, slot| keep(id, slot));
            before - slots.len()
        };
        self.release(removed);
        removed
    }

    /// Closes the environments with these ids (unknown ids are skipped); returns how many closed.
    pub fn close(&self, ids: &[u64]) -> usize {
        let ids: BTreeSet<u64> = ids.iter().copied().collect();
        self.remove_where(|id, _| !ids.contains(&id))
    }

    /// Closes every environment of an owner (a session that ended); returns how many closed.
    pub fn close_owner(&self, owner: u64) -> usize {
        self.remove_where(|_, slot| slot.owner != owner)
    }

    /// Closes the environments of an owner not created, stepped or reset for at least `idle`
    /// (the lease of environments created outside a session); returns how many closed.
    pub fn close_idle(&self, owner: u64, idle: Duration) -> usize {
        let now = self.now_ms();
        let idle = idle.as_millis() as u64;
        self.remove_where(|_, slot| {
            slot.owner != owner || now.saturating_sub(slot.last_used.load(Ordering::Relaxed)) < idle
        })
    }

    /// Payload bytes of one observation of each known id, summed (unknown ids count 0).
    pub fn observation_bytes(&self, ids: &[u64]) -> usize {
        let slots = self.read_slots();
        ids.iter().filter_map(|id| slots.get(id)).map(|s| s.lock().spec.observation_bytes()).sum()
    }

    /// The ids of an owner's environments, ascending.
    pub fn owned(&self, owner: u64) -> Vec<u64> {
        self.read_slots().iter().filter(|(_, s)| s.owner == owner).map(|(&id, _)| id).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn small() -> ObsSpec {
        ObsSpec { width: 16, height: 12, ..ObsSpec::default() }
    }

    fn pool(max_envs: usize) -> EnvPool {
        EnvPool::new(PoolConfig { max_envs, max_batch: 8, ..PoolConfig::default() })
    }

    fn two(pool: &EnvPool, owner: u64) -> Vec<u64> {
        let obs = pool
            .create(owner, vec![HouseSource::Seed(1), HouseSource::Seed(2)], small(), EpisodeConfig::default(), 7)
            .unwrap();
        obs.iter().map(|o| o.env_id).collect()
    }

    fn states(pool: &EnvPool, ids: &[u64]) -> Vec<(State, u32, u64)> {
        let slots = pool.read_slots();
        ids.iter()
            .map(|id| {
                let inner = slots[id].lock();
                (inner.env.state(), inner.env.steps(), inner.env.episode())
            })
            .collect()
    }

    fn invalid(r: Result<Vec<Observation>, PoolError>) -> String {
        match r {
            Err(PoolError::InvalidArgument(m)) => m,
            other => panic!("expected InvalidArgument, got {other:?}"),
        }
    }

    #[test]
    fn a_bad_batch_changes_no_env() {
        let pool = pool(8);
        let ids = two(&pool, 1);
        // move both once so their state is not the start state
        pool.step(&ids, &[4, 5]).unwrap();
        let before = states(&pool, &ids);
        assert!(invalid(pool.step(&ids, &[0, 6])).contains("action 6 at position 1"));
        assert!(invalid(pool.step(&ids, &[0])).contains("2 environment ids but 1 actions"));
        assert!(invalid(pool.step(&[ids[0], ids[0]], &[0, 0])).contains("appears twice"));
        assert!(invalid(pool.step(&[], &[])).contains("empty"));
        assert!(invalid(pool.step(&[ids[0]; 9], &[0; 9])).contains("limit of 8"));
        assert!(matches!(pool.step(&[ids[0], 999], &[0, 0]), Err(PoolError::NotFound(999))));
        assert!(matches!(pool.reset(&[ids[1], 999]), Err(PoolError::NotFound(999))));
        assert_eq!(states(&pool, &ids), before);
        // and a good batch does move them
        let obs = pool.step(&ids, &[4, 4]).unwrap();
        assert!(obs.iter().all(|o| o.done || o.step == 2));
        assert_ne!(states(&pool, &ids), before);
    }

    #[test]
    fn create_validates_before_building_anything() {
        let pool = pool(3);
        let ep = EpisodeConfig::default;
        let bad = |spec: ObsSpec| invalid(pool.create(1, vec![HouseSource::Seed(1)], spec, ep(), 0));
        assert!(bad(ObsSpec { width: 0, ..small() }).contains("view size"));
        assert!(bad(ObsSpec { width: 1024, height: 1024, ..small() }).contains("limit"));
        assert!(bad(ObsSpec { map_size: 0, ..small() }).contains("map_size"));
        assert!(bad(ObsSpec { map_extent: f32::NAN, ..small() }).contains("map_extent"));
        assert!(invalid(pool.create(1, vec![], small(), ep(), 0)).contains("empty"));
        let json = invalid(pool.create(1, vec![HouseSource::Json("{".into())], small(), ep(), 0));
        assert!(json.contains("house 0") && json.contains("JSON"), "{json}");
        let four = (0..4).map(HouseSource::Seed).collect();
        assert!(matches!(pool.create(1, four, small(), ep(), 0), Err(PoolError::ResourceExhausted(_))));
        assert_eq!(pool.active(), 0);
        // the refused calls left the whole budget free
        let three = (0..3).map(HouseSource::Seed).collect();
        assert_eq!(pool.create(1, three, small(), ep(), 0).unwrap().len(), 3);
        assert!(matches!(
            pool.create(1, vec![HouseSource::Seed(9)], small(), ep(), 0),
            Err(PoolError::ResourceExhausted(_))
        ));
    }

    #[test]
    fn same_seed_same_observations_and_shared_worlds() {
        let a = pool(8);
        let b = pool(8);
        let spec = ObsSpec { depth: true, semantic: true, target_mask: true, ..small() };
        let houses = vec![HouseSource::Seed(5), HouseSource::Seed(5), HouseSource::Seed(6)];
        let oa = a.create(1, houses.clone(), spec.clone(), EpisodeConfig::default(), 11).unwrap();
        let ob = b.create(1, houses, spec, EpisodeConfig::default(), 11).unwrap();
        assert_eq!(oa, ob);
        assert_eq!(a.worlds.lock().unwrap().len(), 2, "two envs of one house share one compiled world");
        let ids: Vec<u64> = oa.iter().map(|o| o.env_id).collect();
        for k in 0..20u32 {
            let actions = [k % 6, (k + 2) % 6, (k * 5) % 6];
            assert_eq!(a.step(&ids, &actions).unwrap(), b.step(&ids, &actions).unwrap());
        }
        assert_eq!(oa[0].rgb.len(), 4 * 16 * 12 * 3);
        assert_eq!(oa[0].depth.len(), 4 * 16 * 12);
        assert!(oa[0].free_space_map.is_empty() && oa[0].semantic_maps.is_empty());
    }

    #[test]
    fn finished_episodes_reset_and_report_the_ending_step() {
        let pool = pool(2);
        let episode = EpisodeConfig { max_steps: 3, ..EpisodeConfig::default() };
        let obs = pool.create(1, vec![HouseSource::Seed(3)], small(), episode, 1).unwrap();
        let id = obs[0].env_id;
        let mut ended = 0;
        for _ in 0..7 {
            let o = pool.step(&[id], &[4]).unwrap().remove(0);
            if o.done {
                ended += 1;
                assert_eq!(o.step, 0, "the observation shows the new episode's start");
                assert_eq!(o.episode, ended);
            }
        }
        assert_eq!(ended, 2, "max_steps 3 ends an episode every 3 rotations");
    }

    #[test]
    fn close_owner_and_idle_free_only_their_envs() {
        let pool = pool(8);
        let a = two(&pool, 1);
        let b = two(&pool, 2);
        assert_eq!(pool.active(), 4);
        assert_eq!(pool.owned(1), a);
        assert_eq!(pool.close(&[a[0], 12345]), 1);
        assert_eq!(pool.close_owner(2), 2);
        assert_eq!(pool.active(), 1);
        assert!(matches!(pool.step(&[b[0]], &[0]), Err(PoolError::NotFound(_))));
        assert_eq!(pool.close_idle(1, Duration::from_secs(3600)), 0);
        assert_eq!(pool.close_idle(1, Duration::ZERO), 1);
        assert_eq!(pool.active(), 0);
        // freed slots return to the budget
        assert_eq!(two(&pool, 3).len(), 2);
        assert_ne!(pool.new_owner(), pool.new_owner());
    }

    #[test]
    fn observation_bytes_match_the_observations() {
        let pool = pool(4);
        let spec = ObsSpec {
            depth: true,
            semantic: true,
            free_space_map: true,
            semantic_maps: true,
            target_mask: true,
            map_size: 8,
            ..small()
        };
        let obs = pool.create(1, vec![HouseSource::Seed(4)], spec.clone(), EpisodeConfig::default(), 0).unwrap();
        let o = &obs[0];
        let bytes = o.rgb.len()
            + 4 * o.depth.len()
            + o.semantic.len()
            + o.free_space_map.len()
            + o.semantic_maps.len()
            + o.target_mask.len();
        assert_eq!(spec.observation_bytes(), bytes);
        assert_eq!(pool.observation_bytes(&[o.env_id, o.env_id + 100]), bytes);
        assert!(o.free_space_map.iter().all(|&c| c <= 1));
    }

    #[test]
    fn env_seeds_differ_per_index() {
        let seeds: BTreeSet<u64> = (0..1000).map(|i| env_seed(42, i)).collect();
        assert_eq!(seeds.len(), 1000);
        assert_ne!(env_seed(1, 0), env_seed(2, 0));
        // the seeds env-servers have always given
        assert_eq!(
            [env_seed(42, 0), env_seed(42, 2), env_seed(7, 1000)],
            [0xbdd7_3226_2feb_6e95, 0x5fd3_0d2f_cbef_75e3, 0x0d40_234e_cb0b_7f56]
        );
    }
}
