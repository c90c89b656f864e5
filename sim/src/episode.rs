//! Episodes, goals and rewards (thesis §3.4): a `World` is one compiled house with its navigation
//! grid and cached per-camera view statistics; an `Env` runs seeded episodes of one agent in it,
//! with the goal states of a target, the exact oracle and the reward of eq. 3.5.

use std::collections::BTreeMap;
use std::sync::{Arc, Mutex, OnceLock};

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::category::Category;
use crate::house::{House, HouseError};
use crate::nav::{AGENT_RADIUS, Action, NavGrid, Oracle, State};
use crate::render::{Camera, Frame, Pose, Renderer};
use crate::scene::Scene;

mod start;
pub use start::{DistanceLaw, StartDistances, StartRule, nearest_distance};

/// The number of goal states of a target under `GoalKind::BestViews` (the thesis's five).
pub const BEST_VIEW_GOALS: usize = 5;
/// The ObjectNav success radius in metres, from a cell centre to the object's footprint.
pub const OBJECTNAV_RADIUS: f32 = 1.0;

/// How the goal states of a target are chosen.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum GoalKind {
    /// The thesis's goals: the `BEST_VIEW_GOALS` states whose front view shows the most target
    /// pixels (at least one; ties broken by `State` order).
    #[default]
    BestViews,
    /// The ObjectNav test: every state within `OBJECTNAV_RADIUS` of the object whose front view
    /// shows it.
    ObjectNav,
}

/// The categories an episode may draw its target from (the thesis's setting 1 trains on some
/// targets of a house and tests on the others).
#[derive(Clone, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TargetSet {
    /// Every usable target of the house.
    #[default]
    Any,
    /// Only these categories (each must be a target of the house); one is a fixed target.
    Only(Vec<Category>),
    /// Every usable target of the house but these.
    Except(Vec<Category>),
}

impl TargetSet {
    /// A single fixed target.
    pub fn fixed(target: Category) -> TargetSet {
        TargetSet::Only(vec![target])
    }

    /// Whether `c` may be drawn.
    pub fn allows(&self, c: Category) -> bool {
        match self {
            TargetSet::Any => true,
            TargetSet::Only(v) => v.contains(&c),
            TargetSet::Except(v) => !v.contains(&c),
        }
    }
}

/// `count` poses drawn with `rng` from the free states of `worlds` (a world, then one of its free
/// states, uniformly): the views the renderer's benchmarks render, as (world index, pose).
pub fn sample_poses(worlds: &[Arc<World>], count: usize, rng: &mut impl Rng) -> Vec<(usize, Pose)> {
    let free: Vec<Vec<State>> = worlds.iter().map(|w| w.nav().free_states().collect()).collect();
    if free.iter().any(Vec::is_empty) {
        return Vec::new();
    }
    (0..count)
        .map(|_| {
            let h = rng.random_range(0..worlds.len());
            (h, Pose::from(free[h][rng.random_range(0..free[h].len())]))
        })
        .collect()
}

/// The rules of an episode.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EpisodeConfig {
    /// Steps after which an episode ends as a failure.
    pub max_steps: u32,
    /// The minimal oracle distance (in actions) from the start to the nearest goal under
    /// [`StartRule::Hard`]; relaxed to the farthest reachable states when no state is that far.
    pub min_distance: u32,
    /// How the start is drawn: cogmap's hard rule (the default) or the thesis-calibrated one.
    pub start: StartRule,
    /// The constant k of eq. 3.5; `None` means 1 / (camera width * height), so that a reward is
    /// the fraction of the view the target covers.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reward_scale: Option<f32>,
    /// Added to the reward of the step that reaches a goal (0 in the thesis).
    pub success_reward: f32,
    /// How goal states are chosen.
    pub goal: GoalKind,
    /// The categories each episode draws its target from, uniformly.
    pub targets: TargetSet,
    /// A dense shaping term added to every step's reward (none in the thesis).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub shaping: Option<Shaping>,
}

/// Habitat ObjectNav's dense reward (Batra et al. 2020): `distance * (d_{t-1} - d_t) - step_penalty`,
/// with `d` the oracle distance (in actions) to the nearest goal state. The distance term is
/// potential-based (Ng et al. 1999), so it leaves the optimal policies as they were; the step
/// penalty favours short paths. Pair it with `success_reward` for Habitat's success bonus.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shaping {
    /// Reward per action of oracle distance gained (lost, when negative progress).
    pub distance: f32,
    /// Subtracted from every step's reward.
    pub step_penalty: f32,
}

impl Default for Shaping {
    fn default() -> Self {
        Shaping { distance: 0.1, step_penalty: 0.01 }
    }
}

impl Shaping {
    /// The shaping reward of a step from oracle distance `before` to `after`.
    pub fn reward(&self, before: u32, after: u32) -> f32 {
        self.distance * (before as f32 - after as f32) - self.step_penalty
    }

    fn validate(&self) -> Result<(), String> {
        if self.distance.is_finite() && self.step_penalty.is_finite() {
            Ok(())
        } else {
            Err(format!("shaping {self:?} must be finite"))
        }
    }
}

impl Default for EpisodeConfig {
    fn default() -> Self {
        EpisodeConfig {
            max_steps: 1000,
            min_distance: 5,
            start: StartRule::Hard,
            reward_scale: None,
            success_reward: 0.0,
            goal: GoalKind::BestViews,
            targets: TargetSet::Any,
            shaping: None,
        }
    }
}

/// Why an environment could not be built or reset.
#[derive(Debug, thiserror::Error)]
pub enum EnvError {
    /// No category of the house can serve as a target.
    #[error(
        "the house has no target: no category with exactly one instance has a goal state reachable from another state"
    )]
    NoTargets,
    /// The requested target is not a category with exactly one instance in the house.
    #[error("{} is not a target of this house (targets are categories with exactly one instance)", .0.name())]
    UnknownTarget(Category),
    /// The target set leaves no usable target of the house.
    #[error("no usable target of this house is in the episode's target set {0:?}")]
    NoAllowedTarget(TargetSet),
    /// No free state qualifies as a goal of the target.
    #[error("target {} has no {kind:?} goal state (it is not seen from any free state)", .target.name())]
    NoGoals {
        /// The target.
        target: Category,
        /// The goal rule.
        kind: GoalKind,
    },
    /// Every state that reaches a goal of the target is itself a goal.
    #[error("no start state reaches a goal of target {} in one step or more", .0.name())]
    NoReachableStart(Category),
    /// The episode config or camera is unusable.
    #[error("invalid episode config: {0}")]
    Config(String),
    /// The house was refused.
    #[error(transparent)]
    House(#[from] HouseError),
}

/// The goal states of one target and the oracle towards them.
#[derive(Clone, Debug)]
pub struct Goals {
    /// The target category.
    pub target: Category,
    /// The rule that chose the states.
    pub kind: GoalKind,
    /// The goal states (best first for `BestViews`, in grid order for `ObjectNav`).
    pub states: Vec<State>,
    /// Exact shortest paths to the nearest goal state.
    pub oracle: Oracle,
}

/// Picks the `n` states with the largest positive `count`, largest first, ties broken by `State`
/// order: the thesis's goal states when `count` is the target's pixel count in the front view.
pub fn best_view_goals(states: impl IntoIterator<Item = State>, count: impl Fn(State) -> u32, n: usize) -> Vec<State> {
    let mut ranked: Vec<(u32, State)> = states.into_iter().map(|s| (count(s), s)).filter(|&(c, _)| c > 0).collect();
    ranked.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.cmp(&b.1)));
    ranked.into_iter().take(n).map(|(_, s)| s).collect()
}

/// The distance from a point to an axis-aligned rectangle (0 inside).
fn point_rect_distance(p: [f32; 2], min: [f32; 2], max: [f32; 2]) -> f32 {
    let dx = (min[0] - p[0]).max(p[0] - max[0]).max(0.0);
    let dy = (min[1] - p[1]).max(p[1] - max[1]).max(0.0);
    (dx * dx + dy * dy).sqrt()
}

/// The ObjectNav goal states: those whose cell centre lies within `radius` of the footprint
/// rectangle `min..max` and whose `count` (target pixels in the front view) is positive.
pub fn objectnav_goals(
    states: impl IntoIterator<Item = State>,
    count: impl Fn(State) -> u32,
    min: [f32; 2],
    max: [f32; 2],
    radius: f32,
) -> Vec<State> {
    states.into_iter().filter(|s| point_rect_distance(s.position(), min, max) <= radius && count(*s) > 0).collect()
}

/// The reward rule of eq. 3.5 (after Ye et al. 2018): r_t = k * a_t when a_t exceeds every earlier
/// a_i of the episode (the start view counts as a_0), else 0.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct MaskReward {
    k: f32,
    best: u32,
}

impl MaskReward {
    /// Starts an episode whose start view shows `a0` target pixels.
    pub fn new(k: f32, a0: u32) -> MaskReward {
        MaskReward { k, best: a0 }
    }

    /// The reward for a view showing `a` target pixels.
    pub fn reward(&mut self, a: u32) -> f32 {
        if a > self.best {
            self.best = a;
            self.k * a as f32
        } else {
            0.0
        }
    }

    /// The largest count seen so far.
    pub fn best(&self) -> u32 {
        self.best
    }
}

/// A camera as a map key (its floats by bit pattern).
type CameraKey = (usize, usize, u32, u32);

fn camera_key(c: &Camera) -> CameraKey {
    (c.width, c.height, c.hfov_deg.to_bits(), c.eye_height.to_bits())
}

/// The target-pixel count of every free state's front view for every candidate target, for one camera.
#[derive(Debug)]
struct ViewCounts {
    /// Counts, `row * targets.len() + column`.
    counts: Vec<u32>,
}

/// One house compiled once (scene, navigation grid) and shared by many environments, with the
/// per-camera view statistics and goal sets cached on first use.
#[derive(Debug)]
pub struct World {
    house: House,
    scene: Arc<Scene>,
    nav: NavGrid,
    /// Candidate targets: the categories with exactly one instance, in `Category` order.
    candidates: Vec<Category>,
    /// Free states in `NavGrid::free_states` order.
    free: Vec<State>,
    /// Row in `free` per `state_index`, `u32::MAX` for blocked cells.
    row_of: Vec<u32>,
    counts: Mutex<BTreeMap<CameraKey, Arc<OnceLock<Arc<ViewCounts>>>>>,
    goals: Mutex<BTreeMap<(Category, GoalKind, CameraKey), Arc<Goals>>>,
}

impl World {
    /// Validates and compiles a house: its scene and its navigation grid for `AGENT_RADIUS`.
    pub fn new(house: House) -> Result<World, EnvError> {
        house.validate()?;
        let scene = Arc::new(Scene::new(&house));
        let nav = NavGrid::new(&scene, AGENT_RADIUS);
        let free: Vec<State> = nav.free_states().collect();
        let mut row_of = vec![u32::MAX; nav.state_count()];
        for (row, s) in free.iter().enumerate() {
            if let Some(i) = nav.state_index(*s) {
                row_of[i] = row as u32;
            }
        }
        let candidates = house.unique_categories();
        Ok(World {
            house,
            scene,
            nav,
            candidates,
            free,
            row_of,
            counts: Mutex::new(BTreeMap::new()),
            goals: Mutex::new(BTreeMap::new()),
        })
    }

    /// The house.
    pub fn house(&self) -> &House {
        &self.house
    }

    /// The compiled scene.
    pub fn scene(&self) -> &Arc<Scene> {
        &self.scene
    }

    /// The navigation grid.
    pub fn nav(&self) -> &NavGrid {
        &self.nav
    }

    /// The candidate targets: categories with exactly one instance in the house, in `Category`
    /// order. `targets_for` narrows them to those with reachable goals for a camera.
    pub fn targets(&self) -> Vec<Category> {
        self.candidates.clone()
    }

    /// The targets usable with a goal rule and camera: candidates with at least one goal state and
    /// a non-goal state that reaches one (renders the view statistics on first use).
    pub fn targets_for(&self, kind: GoalKind, camera: &Camera) -> Vec<Category> {
        self.candidates
            .iter()
            .copied()
            .filter(|&t| self.goals(t, kind, camera).is_ok_and(|g| self.has_start(&g)))
            .collect()
    }

    fn has_start(&self, goals: &Goals) -> bool {
        self.free.iter().any(|&s| goals.oracle.distance(s).is_some_and(|d| d > 0))
    }

    /// The goal states of a target under a rule and camera, with their oracle; cached per
    /// (target, kind, camera). The pixel counts come from the per-camera view statistics (one
    /// semantic render of every free state's front view, computed once).
    pub fn goals(&self, target: Category, kind: GoalKind, camera: &Camera) -> Result<Arc<Goals>, EnvError> {
        let Some(column) = self.candidates.iter().position(|&c| c == target) else {
            return Err(EnvError::UnknownTarget(target));
        };
        let key = (target, kind, camera_key(camera));
        if let Some(g) = lock(&self.goals).get(&key) {
            return Ok(g.clone());
        }
        let counts = self.view_counts(camera);
        let n = self.candidates.len();
        let count = |s: State| self.row(s).map_or(0, |r| counts.counts[r * n + column]);
        let states = match kind {
            GoalKind::BestViews => best_view_goals(self.free.iter().copied(), count, BEST_VIEW_GOALS),
            GoalKind::ObjectNav => {
                let Some(object) = self.house.objects.iter().find(|o| o.category == target) else {
                    return Err(EnvError::UnknownTarget(target));
                };
                let [fx, fy] = object.footprint();
                let [px, py] = object.position;
                let (min, max) = ([px - fx / 2.0, py - fy / 2.0], [px + fx / 2.0, py + fy / 2.0]);
                objectnav_goals(self.free.iter().copied(), count, min, max, OBJECTNAV_RADIUS)
            }
        };
        if states.is_empty() {
            return Err(EnvError::NoGoals { target, kind });
        }
        let oracle = Oracle::new(&self.nav, &states);
        let goals = Arc::new(Goals { target, kind, states, oracle });
        // computed outside the lock (cheap); the first insert wins so every caller shares one
        Ok(lock(&self.goals).entry(key).or_insert(goals).clone())
    }

    /// The row of a free state in the view statistics.
    fn row(&self, s: State) -> Option<usize> {
        let i = self.nav.state_index(s)?;
        let r = *self.row_of.get(i)?;
        (r != u32::MAX).then_some(r as usize)
    }

    /// The view statistics of a camera, computed once. Every waiter for the same camera blocks on
    /// one computation; it runs on the calling thread (no nested rayon work while others wait on
    /// the same lock, which could deadlock a saturated pool).
    fn view_counts(&self, camera: &Camera) -> Arc<ViewCounts> {
        let cell = lock(&self.counts).entry(camera_key(camera)).or_default().clone();
        cell.get_or_init(|| {
            let renderer = Renderer::new(self.scene.clone(), *camera);
            let classes: Vec<u8> = self.candidates.iter().map(|c| c.class_id()).collect();
            let mut image = vec![0u8; camera.width * camera.height];
            let mut histogram = [0u32; 256];
            let mut counts = Vec::with_capacity(self.free.len() * classes.len());
            for &s in &self.free {
                renderer.render_semantic(Pose::from(s), &mut image);
                histogram.fill(0);
                for &c in &image {
                    histogram[usize::from(c)] += 1;
                }
                counts.extend(classes.iter().map(|&c| histogram[usize::from(c)]));
            }
            Arc::new(ViewCounts { counts })
        })
        .clone()
    }

    /// Installs view statistics computed by `count` instead of the renderer (tests of episode
    /// logic that must not depend on rendering).
    #[cfg(test)]
    fn set_view_counts(&self, camera: &Camera, count: impl Fn(State, Category) -> u32) {
        let counts =
            self.free.iter().flat_map(|&s| self.candidates.iter().map(move |&c| (s, c))).map(|(s, c)| count(s, c));
        let table = Arc::new(ViewCounts { counts: counts.collect() });
        let cell = lock(&self.counts).entry(camera_key(camera)).or_default().clone();
        assert!(cell.set(table).is_ok(), "view counts already computed");
    }

    /// The target pixels of a state's front view from the statistics, if the state is free.
    fn cached_count(&self, counts: &ViewCounts, s: State, column: usize) -> Option<u32> {
        self.row(s).map(|r| counts.counts[r * self.candidates.len() + column])
    }
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

/// The outcome of one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepResult {
    /// The reward of eq. 3.5 (plus `success_reward` on success, plus the [`Shaping`] term).
    pub reward: f32,
    /// Whether the episode has ended.
    pub done: bool,
    /// Whether it ended at a goal state.
    pub success: bool,
    /// Whether the move was blocked.
    pub collision: bool,
}

/// A summary of one episode.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EpisodeStats {
    /// The episode number (0 for an environment's first).
    pub episode: u64,
    /// Steps taken.
    pub steps: u32,
    /// The undiscounted return.
    pub ret: f32,
    /// Whether a goal state was reached.
    pub success: bool,
    /// The oracle distance of the start: the fewest steps that could have succeeded.
    pub min_steps: u32,
}

/// One agent in one `World`: seeded episodes with a target, goal states, the oracle and rewards.
#[derive(Debug)]
pub struct Env {
    world: Arc<World>,
    camera: Camera,
    renderer: Renderer,
    config: EpisodeConfig,
    k: f32,
    rng: ChaCha8Rng,
    counts: Arc<ViewCounts>,
    goals: Arc<Goals>,
    column: usize,
    state: State,
    pixels: u32,
    reward: MaskReward,
    episode: u64,
    started: bool,
    steps: u32,
    ret: f32,
    last_reward: f32,
    start_distance: u32,
    done: bool,
    success: bool,
}

impl Env {
    /// An environment seeded with `seed`; it starts its first episode (episode 0).
    pub fn new(world: Arc<World>, camera: Camera, config: EpisodeConfig, seed: u64) -> Result<Env, EnvError> {
        camera.validate_in(world.scene.wall_height).map_err(EnvError::Config)?;
        if config.max_steps == 0 {
            return Err(EnvError::Config("max_steps must be at least 1".into()));
        }
        let k = config.reward_scale.unwrap_or(1.0 / (camera.width * camera.height) as f32);
        if !(k.is_finite() && k >= 0.0) {
            return Err(EnvError::Config(format!("reward_scale {k} must be finite and non-negative")));
        }
        if !config.success_reward.is_finite() {
            return Err(EnvError::Config(format!("success_reward {} must be finite", config.success_reward)));
        }
        if let Some(shaping) = &config.shaping {
            shaping.validate().map_err(EnvError::Config)?;
        }
        config.start.validate().map_err(EnvError::Config)?;
        if let TargetSet::Only(only) = &config.targets {
            if only.is_empty() {
                return Err(EnvError::Config("the target set is empty".into()));
            }
            if let Some(&t) = only.iter().find(|t| !world.candidates.contains(t)) {
                return Err(EnvError::UnknownTarget(t));
            }
        }
        let counts = world.view_counts(&camera);
        let renderer = Renderer::new(world.scene.clone(), camera);
        // placeholders until the first reset fills them in
        let fixed = match &config.targets {
            TargetSet::Only(only) => only.first().copied(),
            _ => None,
        };
        let first = fixed.or_else(|| world.candidates.first().copied()).ok_or(EnvError::NoTargets)?;
        let placeholder = Arc::new(Goals {
            target: first,
            kind: config.goal,
            states: Vec::new(),
            oracle: Oracle::new(&world.nav, &[]),
        });
        let mut env = Env {
            world,
            camera,
            renderer,
            config,
            k,
            rng: ChaCha8Rng::seed_from_u64(seed),
            counts,
            goals: placeholder,
            column: 0,
            state: State { x: 0, y: 0, heading: 0 },
            pixels: 0,
            reward: MaskReward::new(k, 0),
            episode: 0,
            started: false,
            steps: 0,
            ret: 0.0,
            last_reward: 0.0,
            start_distance: 0,
            done: true,
            success: false,
        };
        env.reset()?;
        Ok(env)
    }

    /// Starts a new episode: the target is drawn uniformly among `config.targets` (a set of one
    /// is fixed and draws nothing; `Any` and `Except` draw among the house's usable targets), then
    /// the start by `config.start` (see [`StartRule`]). Every draw comes from the environment's
    /// seeded generator.
    pub fn reset(&mut self) -> Result<(), EnvError> {
        let target = self.draw_target()?;
        let goals = self.world.goals(target, self.config.goal, &self.camera)?;
        let reachable: Vec<(State, u32)> =
            self.world.free.iter().filter_map(|&s| goals.oracle.distance(s).map(|d| (s, d))).collect();
        let (start, d) = self
            .config
            .start
            .draw(&reachable, self.config.min_distance, &mut self.rng)
            .ok_or(EnvError::NoReachableStart(target))?;
        self.column = self.world.candidates.iter().position(|&c| c == target).ok_or(EnvError::UnknownTarget(target))?;
        self.goals = goals;
        self.begin(start, d);
        Ok(())
    }

    /// The next episode's target, drawn from `config.targets`.
    fn draw_target(&mut self) -> Result<Category, EnvError> {
        Ok(match &self.config.targets {
            TargetSet::Only(only) if only.len() == 1 => only[0],
            TargetSet::Only(only) => only[self.rng.random_range(0..only.len())],
            set => {
                let targets: Vec<Category> = self
                    .world
                    .targets_for(self.config.goal, &self.camera)
                    .into_iter()
                    .filter(|&t| set.allows(t))
                    .collect();
                if targets.is_empty() {
                    return Err(if matches!(set, TargetSet::Any) {
                        EnvError::NoTargets
                    } else {
                        EnvError::NoAllowedTarget(set.clone())
                    });
                }
                targets[self.rng.random_range(0..targets.len())]
            }
        })
    }

    /// Puts the agent at `start` (oracle distance `d`) and clears the episode's counters.
    fn begin(&mut self, start: State, d: u32) {
        if self.started {
            self.episode += 1;
        }
        self.started = true;
        self.state = start;
        self.start_distance = d;
        self.pixels = self.count(start);
        self.reward = MaskReward::new(self.k, self.pixels);
        self.steps = 0;
        self.ret = 0.0;
        self.done = false;
        self.success = false;
    }

    fn count(&self, s: State) -> u32 {
        self.world
            .cached_count(&self.counts, s, self.column)
            .unwrap_or_else(|| self.renderer.count_class(Pose::from(s), self.goals.target.class_id()))
    }

    /// Takes one action. Collisions leave the agent in place and do not end the episode; reaching a
    /// goal ends it as a success, reaching `max_steps` as a failure. Stepping a finished episode
    /// does nothing and returns a done result with zero reward (reset it first).
    pub fn step(&mut self, action: Action) -> StepResult {
        if self.done {
            return StepResult { reward: 0.0, done: true, success: self.success, collision: false };
        }
        let before = self.goals.oracle.distance(self.state);
        let (next, collision) = self.world.nav.step(self.state, action);
        self.state = next;
        self.steps += 1;
        self.pixels = self.count(next);
        let mut reward = self.reward.reward(self.pixels);
        let after = self.goals.oracle.distance(next);
        if let (Some(shaping), Some(b)) = (&self.config.shaping, before) {
            reward += shaping.reward(b, after.unwrap_or(b));
        }
        if after == Some(0) {
            self.done = true;
            self.success = true;
            reward += self.config.success_reward;
        } else if self.steps >= self.config.max_steps {
            self.done = true;
        }
        self.ret += reward;
        self.last_reward = reward;
        StepResult { reward, done: self.done, success: self.success, collision }
    }

    /// The agent's state.
    pub fn state(&self) -> State {
        self.state
    }

    /// The episode's target.
    pub fn target(&self) -> Category {
        self.goals.target
    }

    /// The episode's goal states and oracle.
    pub fn goals(&self) -> &Arc<Goals> {
        &self.goals
    }

    /// Steps taken in the episode.
    pub fn steps(&self) -> u32 {
        self.steps
    }

    /// The reward of the episode's last step (0 before its first), what a policy with memory sees
    /// as its previous reward.
    pub fn last_reward(&self) -> f32 {
        if self.steps == 0 { 0.0 } else { self.last_reward }
    }

    /// The current episode number (0 for the first).
    pub fn episode(&self) -> u64 {
        self.episode
    }

    /// Target pixels in the current front view (a_t).
    pub fn target_pixels(&self) -> u32 {
        self.pixels
    }

    /// The oracle distance of the current state.
    pub fn min_steps(&self) -> u32 {
        self.goals.oracle.distance(self.state).unwrap_or(u32::MAX)
    }

    /// The oracle distance of the episode's start.
    pub fn episode_min_steps(&self) -> u32 {
        self.start_distance
    }

    /// Whether the episode has ended.
    pub fn done(&self) -> bool {
        self.done
    }

    /// The optimal actions at the current state (empty at a goal).
    pub fn optimal_actions(&self) -> Vec<Action> {
        self.goals.oracle.optimal_actions(&self.world.nav, self.state)
    }

    /// The summary of the current (or just finished) episode.
    pub fn stats(&self) -> EpisodeStats {
        EpisodeStats {
            episode: self.episode,
            steps: self.steps,
            ret: self.ret,
            success: self.success,
            min_steps: self.start_distance,
        }
    }

    /// The episode config.
    pub fn config(&self) -> &EpisodeConfig {
        &self.config
    }

    /// The reward constant k in use.
    pub fn reward_scale(&self) -> f32 {
        self.k
    }

    /// The renderer of this environment's camera.
    pub fn renderer(&self) -> &Renderer {
        &self.renderer
    }

    /// The shared world.
    pub fn world(&self) -> &Arc<World> {
        &self.world
    }

    /// The camera.
    pub fn camera(&self) -> &Camera {
        &self.camera
    }

    /// Renders the 4 cross views (front, right, back, left) of the current state.
    pub fn render_views(&self, frames: &mut [Frame; 4]) {
        self.renderer.render_cross_views(self.state, frames);
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;
    use crate::nav::tests::two_room_house;
    use proptest::prelude::*;
    use rand::Rng;

    fn st(x: i32, y: i32, heading: u8) -> State {
        State { x, y, heading }
    }

    #[test]
    fn best_view_goals_picks_the_largest_counts_with_state_order_ties() {
        let states: Vec<State> = (0..6).flat_map(|x| (0..4).map(move |h| st(x, 2, h))).collect();
        let count = |s: State| match (s.x, s.heading) {
            (5, 3) => 50,
            (1, 0) | (4, 2) | (0, 1) => 20, // a three-way tie
            (3, 3) => 20,
            (2, 2) => 7,
            (0, 0) => 1,
            _ => 0,
        };
        let goals = best_view_goals(states.iter().rev().copied(), count, 5);
        assert_eq!(goals, vec![st(5, 2, 3), st(0, 2, 1), st(1, 2, 0), st(3, 2, 3), st(4, 2, 2)]);
        // the same set whatever the input order
        assert_eq!(best_view_goals(states.iter().copied(), count, 5), goals);
        // only states that see the target qualify
        assert_eq!(best_view_goals(states.iter().copied(), count, 10).len(), 7);
        assert!(best_view_goals(states.iter().copied(), |_| 0, 5).is_empty());
    }

    #[test]
    fn objectnav_goals_need_proximity_and_visibility() {
        let states: Vec<State> = (0..20).map(|x| st(x, 0, 0)).collect();
        // footprint x 1.0..1.4; cell centres (x + 0.5) * 0.2; within 1.0 m: centres 0.1..2.4
        let goals = objectnav_goals(states.iter().copied(), |s| u32::from(s.x != 3), [1.0, -0.5], [1.4, 0.5], 1.0);
        let xs: Vec<i32> = goals.iter().map(|s| s.x).collect();
        assert_eq!(xs, vec![0, 1, 2, 4, 5, 6, 7, 8, 9, 10, 11]);
    }

    #[test]
    fn reward_only_on_a_new_maximum_scaled_by_k() {
        let mut r = MaskReward::new(0.5, 3);
        let seq = [1, 3, 5, 4, 5, 8, 0, 9];
        let got: Vec<f32> = seq.iter().map(|&a| r.reward(a)).collect();
        assert_eq!(got, vec![0.0, 0.0, 2.5, 0.0, 0.0, 4.0, 0.0, 4.5]);
        assert_eq!(r.best(), 9);
        // a start that already sees nothing: the first glimpse pays
        let mut r = MaskReward::new(1.0 / 4096.0, 0);
        assert_eq!(r.reward(0), 0.0);
        assert_eq!(r.reward(2048), 0.5);
    }

    /// A synthetic pixel count: each target is "seen" from cells near a spot of its own, most from
    /// heading 0 at the spot itself; the rug is never seen.
    fn synthetic(s: State, c: Category) -> u32 {
        let spot = match c {
            Category::Bed => (30, 8),
            Category::Television => (33, 16),
            Category::Sofa => (8, 15),
            Category::PottedPlant => (6, 6),
            Category::Microwave => (36, 10),
            _ => return 0,
        };
        let d = (s.x - spot.0).abs() + (s.y - spot.1).abs();
        let base = (12 - d).max(0) as u32 * 10;
        if base == 0 { 0 } else { base + u32::from(s.heading == 0) * 5 }
    }

    fn synthetic_world(with_door: bool) -> (Arc<World>, Camera) {
        let world = Arc::new(World::new(two_room_house(with_door)).unwrap());
        let camera = Camera::default();
        world.set_view_counts(&camera, synthetic);
        (world, camera)
    }

    #[test]
    fn world_targets_and_goals_from_view_counts() {
        let (world, camera) = synthetic_world(true);
        let all = world.targets();
        assert_eq!(all.len(), 6);
        let usable = world.targets_for(GoalKind::BestViews, &camera);
        assert!(!usable.contains(&Category::Rug) && usable.len() == 5, "{usable:?}");
        let g = world.goals(Category::Bed, GoalKind::BestViews, &camera).unwrap();
        // the spot scores 125 facing east and 120 otherwise; its neighbours 115 facing east, tied,
        // so State order picks the west one
        assert_eq!(g.states, vec![st(30, 8, 0), st(30, 8, 1), st(30, 8, 2), st(30, 8, 3), st(29, 8, 0)]);
        assert!(Arc::ptr_eq(&g, &world.goals(Category::Bed, GoalKind::BestViews, &camera).unwrap()));
        assert!(matches!(
            world.goals(Category::Rug, GoalKind::BestViews, &camera),
            Err(EnvError::NoGoals { target: Category::Rug, .. })
        ));
        assert!(matches!(
            world.goals(Category::Piano, GoalKind::BestViews, &camera),
            Err(EnvError::UnknownTarget(Category::Piano))
        ));
        // ObjectNav: near the bed (x 5.8..7.2, y 2.8..4.8) and seen
        let g = world.goals(Category::Bed, GoalKind::ObjectNav, &camera).unwrap();
        assert!(!g.states.is_empty());
        for s in &g.states {
            assert!(synthetic(*s, Category::Bed) > 0);
            assert!(point_rect_distance(s.position(), [5.8, 2.8], [7.2, 4.8]) <= 1.0);
        }
    }

    #[derive(Debug, PartialEq)]
    struct Trace {
        target: Category,
        start: State,
        steps: Vec<(State, StepResult)>,
    }

    fn run(env: &mut Env, episodes: usize, seed: u64) -> Vec<Trace> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut out = Vec::new();
        for _ in 0..episodes {
            let mut t = Trace { target: env.target(), start: env.state(), steps: Vec::new() };
            while !env.done() {
                let a = Action::ALL[rng.random_range(0..6)];
                let r = env.step(a);
                t.steps.push((env.state(), r));
            }
            out.push(t);
            env.reset().unwrap();
        }
        out
    }

    fn config(max_steps: u32) -> EpisodeConfig {
        EpisodeConfig { max_steps, ..EpisodeConfig::default() }
    }

    #[test]
    fn same_seed_same_episodes_different_seed_different_episodes() {
        let (world, camera) = synthetic_world(true);
        let mk = |seed| Env::new(world.clone(), camera, config(40), seed).unwrap();
        let a = run(&mut mk(7), 12, 1);
        let b = run(&mut mk(7), 12, 1);
        assert_eq!(a, b);
        let c = run(&mut mk(8), 12, 1);
        assert_ne!(
            a.iter().map(|t| (t.target, t.start)).collect::<Vec<_>>(),
            c.iter().map(|t| (t.target, t.start)).collect::<Vec<_>>()
        );
        // targets vary across episodes and never include the unseen rug
        let targets: std::collections::BTreeSet<Category> = a.iter().map(|t| t.target).collect();
        assert!(targets.len() >= 2 && !targets.contains(&Category::Rug));
    }

    #[test]
    fn starts_are_far_enough_and_reach_every_goal() {
        for with_door in [true, false] {
            let (world, camera) = synthetic_world(with_door);
            let cfg = EpisodeConfig { min_distance: 12, ..EpisodeConfig::default() };
            let mut env = Env::new(world.clone(), camera, cfg, 3).unwrap();
            for i in 0..30 {
                assert_eq!(env.episode(), i);
                let s = env.state();
                let d = env.goals().oracle.distance(s).unwrap();
                assert!(d >= 12, "{d}");
                assert_eq!(env.episode_min_steps(), d);
                assert_eq!(env.min_steps(), d);
                assert!(world.nav().is_free(s.x, s.y));
                for &g in &env.goals().states {
                    assert!(Oracle::new(world.nav(), &[g]).distance(s).is_some(), "goal {g:?} from {s:?}");
                }
                env.reset().unwrap();
            }
        }
    }

    /// The shaping term adds `distance` per oracle step gained, minus the step penalty, to the
    /// thesis's reward: the oracle's actions earn the gain on every step, and the same episode
    /// without shaping differs by exactly that term.
    #[test]
    fn shaping_pays_for_oracle_progress_and_charges_every_step() {
        let (world, camera) = synthetic_world(true);
        let shaping = Shaping { distance: 0.25, step_penalty: 0.01 };
        let plain_cfg = EpisodeConfig { min_distance: 8, success_reward: 1.0, ..EpisodeConfig::default() };
        let shaped_cfg = EpisodeConfig { shaping: Some(shaping), ..plain_cfg.clone() };
        let mut plain = Env::new(world.clone(), camera, plain_cfg, 9).unwrap();
        let mut shaped = Env::new(world.clone(), camera, shaped_cfg, 9).unwrap();
        assert_eq!(plain.state(), shaped.state());
        let mut steps = 0;
        while !shaped.done() {
            let d = shaped.min_steps();
            let a = shaped.optimal_actions()[0];
            let (p, s) = (plain.step(a), shaped.step(a));
            assert_eq!(shaped.min_steps(), d - 1);
            assert!((s.reward - p.reward - (0.25 - 0.01)).abs() < 1e-6, "{s:?} vs {p:?}");
            steps += 1;
        }
        assert!(shaped.stats().success && steps >= 8);
        // a blocked or sideways step gains nothing and pays the penalty; moving away costs
        shaped.reset().unwrap();
        plain.reset().unwrap();
        for a in Action::ALL {
            let d = shaped.min_steps();
            let (p, s) = (plain.step(a), shaped.step(a));
            let gained = d as f32 - shaped.min_steps() as f32;
            assert!((s.reward - p.reward - (0.25 * gained - 0.01)).abs() < 1e-6);
        }
        let bad = EpisodeConfig {
            shaping: Some(Shaping { distance: f32::NAN, step_penalty: 0.0 }),
            ..EpisodeConfig::default()
        };
        assert!(matches!(Env::new(world, camera, bad, 0), Err(EnvError::Config(_))));
    }

    #[test]
    fn min_distance_relaxes_to_the_farthest_states() {
        let (world, camera) = synthetic_world(true);
        let cfg = EpisodeConfig {
            min_distance: 100_000,
            targets: TargetSet::fixed(Category::Bed),
            ..EpisodeConfig::default()
        };
        let mut env = Env::new(world.clone(), camera, cfg, 5).unwrap();
        let far = world.nav().free_states().filter_map(|s| env.goals().oracle.distance(s)).max().unwrap();
        assert!(far > 30);
        for _ in 0..5 {
            assert_eq!(env.episode_min_steps(), far);
            env.reset().unwrap();
        }
    }

    fn calibrated(law: DistanceLaw, parameter: f64, max_distance: u32) -> EpisodeConfig {
        EpisodeConfig {
            start: StartRule::ThesisCalibrated(StartDistances { law, parameter, max_distance }),
            targets: TargetSet::fixed(Category::Bed),
            ..EpisodeConfig::default()
        }
    }

    #[test]
    fn calibrated_starts_follow_their_law_seeded() {
        let (world, camera) = synthetic_world(true);
        let cfg = calibrated(DistanceLaw::Geometric, 0.5, 6);
        let starts = |seed| {
            let mut env = Env::new(world.clone(), camera, cfg.clone(), seed).unwrap();
            let mut out = Vec::new();
            for _ in 0..400 {
                let (s, d) = (env.state(), env.episode_min_steps());
                assert_eq!(env.goals().oracle.distance(s), Some(d));
                assert!((1..=6).contains(&d), "{d}");
                out.push((s, d));
                env.reset().unwrap();
            }
            out
        };
        let a = starts(4);
        assert_eq!(a, starts(4), "seeded");
        assert_ne!(a, starts(5));
        // P(1) = 32/63, P(6) = 1/63: about 203 and 6 of 400
        let at = |d| a.iter().filter(|x| x.1 == d).count();
        assert!(
            (160..250).contains(&at(1)) && at(6) < 20 && at(1) > at(2) && at(2) > at(3),
            "{:?}",
            (1..=6).map(at).collect::<Vec<_>>()
        );
        // min_distance does not bound the calibrated rule
        assert!(at(1) > 0 && cfg.min_distance == 5);
    }

    #[test]
    fn calibrated_starts_beyond_the_house_fall_back_to_the_farthest() {
        let (world, camera) = synthetic_world(true);
        let mut env = Env::new(world.clone(), camera, calibrated(DistanceLaw::Geometric, 1.0, 100_000), 2).unwrap();
        let far = world.nav().free_states().filter_map(|s| env.goals().oracle.distance(s)).max().unwrap();
        assert!(far < 1000);
        let mut farthest = 0;
        for _ in 0..50 {
            let d = env.episode_min_steps();
            assert!((1..=far).contains(&d));
            farthest += usize::from(d == far);
            env.reset().unwrap();
        }
        assert!(farthest > 45, "nearly every draw is beyond the house: {farthest}");
        let bad = Env::new(world, camera, calibrated(DistanceLaw::Geometric, 2.0, 10), 0);
        assert!(matches!(bad, Err(EnvError::Config(m)) if m.contains("parameter")));
    }

    #[test]
    fn configs_without_a_start_rule_read_as_hard() {
        let old = r#"{"max_steps":100,"min_distance":5,"success_reward":1.0,"goal":"best_views","targets":"any"}"#;
        let cfg: EpisodeConfig = serde_json::from_str(old).unwrap();
        assert_eq!(cfg.start, StartRule::Hard);
        assert_eq!(cfg, EpisodeConfig { max_steps: 100, success_reward: 1.0, ..EpisodeConfig::default() });
    }

    #[test]
    fn max_steps_ends_as_failure_and_finished_episodes_stay_done() {
        let (world, camera) = synthetic_world(true);
        let mut env = Env::new(world, camera, config(3), 11).unwrap();
        for i in 0..3 {
            let r = env.step(Action::RotateLeft);
            assert!(!r.collision && !r.success);
            assert_eq!(r.done, i == 2);
        }
        let stats = env.stats();
        assert_eq!((stats.steps, stats.success, stats.episode), (3, false, 0));
        let r = env.step(Action::MoveForward);
        assert_eq!(r, StepResult { reward: 0.0, done: true, success: false, collision: false });
        assert_eq!(env.steps(), 3);
        env.reset().unwrap();
        assert_eq!((env.episode(), env.steps(), env.done()), (1, 0, false));
    }

    #[test]
    fn following_the_oracle_succeeds_with_mask_rewards() {
        let (world, camera) = synthetic_world(true);
        let cfg = EpisodeConfig { success_reward: 10.0, ..EpisodeConfig::default() };
        let mut env = Env::new(world.clone(), camera, cfg, 21).unwrap();
        let k = env.reward_scale();
        assert_eq!(k, 1.0 / 4096.0);
        let mut rewarded = 0;
        for _ in 0..10 {
            let target = env.target();
            let path = env.goals().oracle.path(world.nav(), env.state()).unwrap();
            assert_eq!(path.len() as u32, env.episode_min_steps());
            let mut best = synthetic(env.state(), target);
            assert_eq!(env.target_pixels(), best);
            let mut ret = 0.0;
            for (i, &a) in path.iter().enumerate() {
                assert!(env.optimal_actions().contains(&a));
                let r = env.step(a);
                let px = synthetic(env.state(), target);
                assert_eq!(env.target_pixels(), px);
                let last = i + 1 == path.len();
                let want = if px > best { k * px as f32 } else { 0.0 } + if last { 10.0 } else { 0.0 };
                rewarded += usize::from(px > best);
                best = best.max(px);
                assert_eq!(r.reward, want);
                assert_eq!((r.done, r.success), (last, last));
                ret += r.reward;
            }
            assert_eq!(env.min_steps(), 0);
            let stats = env.stats();
            assert!(stats.success && stats.steps == stats.min_steps && stats.ret == ret);
            env.reset().unwrap();
        }
        assert!(rewarded > 10);
    }

    #[test]
    fn target_sets_restrict_the_drawn_targets() {
        let (world, camera) = synthetic_world(true);
        let usable = world.targets_for(GoalKind::BestViews, &camera);
        let drawn = |targets: TargetSet| {
            let mut env = Env::new(world.clone(), camera, EpisodeConfig { targets, ..config(5) }, 3).unwrap();
            let mut seen = std::collections::BTreeSet::new();
            for _ in 0..60 {
                seen.insert(env.target());
                env.reset().unwrap();
            }
            seen
        };
        let set = |v: &[Category]| v.iter().copied().collect::<std::collections::BTreeSet<_>>();
        assert_eq!(drawn(TargetSet::Any), set(&usable));
        let two = vec![usable[0], usable[2]];
        assert_eq!(drawn(TargetSet::Only(two.clone())), set(&two));
        let rest: Vec<Category> = usable.iter().copied().filter(|t| !two.contains(t)).collect();
        assert_eq!(drawn(TargetSet::Except(two)), set(&rest));
        assert_eq!(drawn(TargetSet::fixed(usable[1])), set(&usable[1..2]));
        let none =
            Env::new(world.clone(), camera, EpisodeConfig { targets: TargetSet::Except(usable), ..config(5) }, 0);
        assert!(matches!(none, Err(EnvError::NoAllowedTarget(TargetSet::Except(_)))));
        let empty = Env::new(world.clone(), camera, EpisodeConfig { targets: TargetSet::Only(vec![]), ..config(5) }, 0);
        assert!(matches!(empty, Err(EnvError::Config(_))));
    }

    #[test]
    fn bad_configs_are_refused() {
        let (world, camera) = synthetic_world(true);
        let bad = |cfg: EpisodeConfig| Env::new(world.clone(), camera, cfg, 0).unwrap_err();
        assert!(matches!(bad(config(0)), EnvError::Config(_)));
        assert!(matches!(
            bad(EpisodeConfig { reward_scale: Some(f32::NAN), ..EpisodeConfig::default() }),
            EnvError::Config(_)
        ));
        assert!(matches!(
            bad(EpisodeConfig { targets: TargetSet::fixed(Category::Piano), ..EpisodeConfig::default() }),
            EnvError::UnknownTarget(Category::Piano)
        ));
        assert!(matches!(
            bad(EpisodeConfig { targets: TargetSet::fixed(Category::Rug), ..EpisodeConfig::default() }),
            EnvError::NoGoals { .. }
        ));
        let cam = Camera { width: 0, ..Camera::default() };
        assert!(matches!(Env::new(world.clone(), cam, EpisodeConfig::default(), 0), Err(EnvError::Config(_))));
        // an eye at or above the ceiling would see the ceiling below the horizon
        let wall = world.scene.wall_height;
        for eye in [wall, wall + 0.5] {
            let cam = Camera { eye_height: eye, ..camera };
            match Env::new(world.clone(), cam, EpisodeConfig::default(), 0) {
                Err(EnvError::Config(m)) => assert!(m.contains("ceiling"), "{m}"),
                other => panic!("eye height {eye} m in a house {wall} m high: {:?}", other.map(|_| ())),
            }
        }
        let mut house = two_room_house(true);
        house.objects.clear();
        let world = Arc::new(World::new(house).unwrap());
        world.set_view_counts(&camera, synthetic);
        assert!(matches!(Env::new(world, camera, EpisodeConfig::default(), 0), Err(EnvError::NoTargets)));
        let mut house = two_room_house(true);
        house.width = f32::NAN;
        assert!(matches!(World::new(house), Err(EnvError::House(_))));
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(24))]

        #[test]
        fn episodes_are_consistent_under_random_actions(seed in any::<u64>(), actions in prop::collection::vec(0usize..6, 1..200)) {
            let (world, camera) = synthetic_world(seed % 2 == 0);
            let mut env = Env::new(world.clone(), camera, config(150), seed).unwrap();
            let mut best = env.target_pixels();
            for &a in &actions {
                if env.done() {
                    prop_assert!(env.stats().success || env.steps() == 150);
                    env.reset().unwrap();
                    best = env.target_pixels();
                }
                let before = env.state();
                let d0 = env.min_steps();
                let r = env.step(Action::ALL[a]);
                let s = env.state();
                prop_assert_eq!(r.collision, s == before && a < 4);
                prop_assert!(world.nav().is_free(s.x, s.y));
                prop_assert!(env.min_steps().abs_diff(d0) <= 1);
                prop_assert_eq!(r.success, env.min_steps() == 0);
                prop_assert_eq!(r.reward > 0.0, env.target_pixels() > best);
                best = best.max(env.target_pixels());
            }
        }
    }

    /// A small camera keeps the rendering tests quick.
    fn small_camera() -> Camera {
        Camera { width: 32, height: 32, ..Camera::default() }
    }

    #[test]
    fn rendered_goals_are_the_best_views() {
        let world = Arc::new(World::new(two_room_house(true)).unwrap());
        let camera = small_camera();
        let renderer = Renderer::new(world.scene().clone(), camera);
        let g = world.goals(Category::Bed, GoalKind::BestViews, &camera).unwrap();
        let class = Category::Bed.class_id();
        let count = |s: State| renderer.count_class(Pose::from(s), class);
        // brute force with count_class over every free state gives the same five
        let want = best_view_goals(world.nav().free_states(), count, BEST_VIEW_GOALS);
        assert_eq!(g.states, want);
        assert_eq!(g.states.len(), 5);
        assert!(count(g.states[0]) > 50, "{}", count(g.states[0]));
        let targets = world.targets_for(GoalKind::BestViews, &camera);
        assert!(targets.contains(&Category::Bed) && targets.contains(&Category::Sofa), "{targets:?}");
        // the cached table agrees with count_class wherever the environment looks
        let mut env = Env::new(world.clone(), camera, EpisodeConfig::default(), 4).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        for _ in 0..300 {
            if env.done() {
                env.reset().unwrap();
            }
            env.step(Action::ALL[rng.random_range(0..6)]);
            let want = renderer.count_class(Pose::from(env.state()), env.target().class_id());
            assert_eq!(env.target_pixels(), want);
        }
        let mut frames: [Frame; 4] = std::array::from_fn(|_| Frame::new(1, 1));
        env.render_views(&mut frames);
        assert!(frames.iter().all(|f| f.width == 32 && f.semantic.len() == 32 * 32));
        let mask = frames[0].semantic.iter().filter(|&&c| c == env.target().class_id()).count() as u32;
        assert_eq!(mask, env.target_pixels());
    }

    #[test]
    fn rendered_objectnav_goals_are_near_and_see_the_object() {
        let world = Arc::new(World::new(two_room_house(true)).unwrap());
        let camera = small_camera();
        let renderer = Renderer::new(world.scene().clone(), camera);
        let g = world.goals(Category::Sofa, GoalKind::ObjectNav, &camera).unwrap();
        assert!(g.states.len() > 5);
        // sofa at (2.0, 4.4), rotation 2, footprint 1.8 x 0.8
        for s in &g.states {
            assert!(point_rect_distance(s.position(), [1.1, 4.0], [2.9, 4.8]) <= 1.0);
            assert!(renderer.count_class(Pose::from(*s), Category::Sofa.class_id()) > 0);
        }
        let cfg = EpisodeConfig {
            goal: GoalKind::ObjectNav,
            targets: TargetSet::fixed(Category::Sofa),
            ..EpisodeConfig::default()
        };
        let mut env = Env::new(world.clone(), camera, cfg, 2).unwrap();
        let path = env.goals().oracle.path(world.nav(), env.state()).unwrap();
        let last = path.iter().map(|&a| env.step(a)).last().unwrap();
        assert!(last.done && last.success);
    }

    #[test]
    fn generated_houses_give_reachable_successful_episodes() {
        for seed in [1u64, 2] {
            let world = Arc::new(World::new(crate::procgen::generate(seed)).unwrap());
            let camera = small_camera();
            let targets = world.targets_for(GoalKind::BestViews, &camera);
            assert!(targets.len() >= 3, "seed {seed}: {targets:?}");
            let mut env = Env::new(world.clone(), camera, EpisodeConfig::default(), seed).unwrap();
            let mut total = 0.0;
            for _ in 0..6 {
                let start = env.state();
                assert!(targets.contains(&env.target()));
                assert!(env.episode_min_steps() >= 5);
                for &g in &env.goals().states {
                    assert!(Oracle::new(world.nav(), &[g]).distance(start).is_some());
                }
                let path = env.goals().oracle.path(world.nav(), start).unwrap();
                let class = env.target().class_id();
                let renderer = env.renderer().clone();
                let mut best = renderer.count_class(Pose::from(start), class);
                let k = env.reward_scale();
                for &a in &path {
                    let r = env.step(a);
                    assert!(!r.collision);
                    let px = renderer.count_class(Pose::from(env.state()), class);
                    assert_eq!(r.reward, if px > best { k * px as f32 } else { 0.0 });
                    best = best.max(px);
                }
                assert!(env.done() && env.stats().success && env.target_pixels() > 0);
                total += env.stats().ret;
                env.reset().unwrap();
            }
            assert!(total > 0.5, "seed {seed}: return {total}");
        }
    }
}
