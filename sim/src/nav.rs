//! The thesis's discrete navigation setting (§3.4): a 0.2 m grid, 4 headings and 6 actions.

use std::collections::VecDeque;

use serde::{Deserialize, Serialize};

use crate::scene::{NO_ROOM, Scene};

/// Grid cell size in metres; one move covers one cell.
pub const CELL: f32 = 0.2;
/// Default agent radius in metres: a cell is free when a disc this size at its centre touches no obstacle.
pub const AGENT_RADIUS: f32 = 0.2;

/// The 6 discrete actions. Moves go one cell; turns go 90°.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[repr(u8)]
pub enum Action {
    /// One cell along the heading.
    MoveForward = 0,
    /// One cell against the heading.
    MoveBackward = 1,
    /// One cell to the left, keeping the heading.
    ShiftLeft = 2,
    /// One cell to the right, keeping the heading.
    ShiftRight = 3,
    /// Turn 90° counter-clockwise.
    RotateLeft = 4,
    /// Turn 90° clockwise.
    RotateRight = 5,
}

impl Action {
    /// Every action, in wire order.
    pub const ALL: [Action; 6] = [
        Action::MoveForward,
        Action::MoveBackward,
        Action::ShiftLeft,
        Action::ShiftRight,
        Action::RotateLeft,
        Action::RotateRight,
    ];

    /// The action with a wire index, if it is one of the 6.
    pub fn from_index(i: u32) -> Option<Action> {
        Action::ALL.get(i as usize).copied()
    }

    /// The wire index.
    pub fn index(self) -> usize {
        self as usize
    }

    /// The snake_case name.
    pub fn name(self) -> &'static str {
        match self {
            Action::MoveForward => "move_forward",
            Action::MoveBackward => "move_backward",
            Action::ShiftLeft => "shift_left",
            Action::ShiftRight => "shift_right",
            Action::RotateLeft => "rotate_left",
            Action::RotateRight => "rotate_right",
        }
    }
}

/// The unit step of each heading: 0 = +x (east), 1 = +y (north), 2 = -x, 3 = -y.
pub const HEADING_STEP: [(i32, i32); 4] = [(1, 0), (0, 1), (-1, 0), (0, -1)];

/// An agent state: a grid cell and a heading.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct State {
    /// Cell column (x = (x + 0.5) * CELL metres).
    pub x: i32,
    /// Cell row (y = (y + 0.5) * CELL metres).
    pub y: i32,
    /// Heading 0..4 (see `HEADING_STEP`).
    pub heading: u8,
}

impl State {
    /// The cell centre in metres.
    pub fn position(&self) -> [f32; 2] {
        [(self.x as f32 + 0.5) * CELL, (self.y as f32 + 0.5) * CELL]
    }

    /// The heading as an angle in radians, counter-clockwise from +x.
    pub fn yaw(&self) -> f32 {
        f32::from(self.heading % 4) * std::f32::consts::FRAC_PI_2
    }

    /// The state an action leads to if nothing is in the way (moves are not checked here).
    pub fn apply(&self, action: Action) -> State {
        let h = usize::from(self.heading % 4);
        let (fx, fy) = HEADING_STEP[h];
        // right of heading h is heading h - 1
        let (rx, ry) = HEADING_STEP[(h + 3) % 4];
        let moved = |dx: i32, dy: i32| State { x: self.x + dx, y: self.y + dy, heading: self.heading };
        match action {
            Action::MoveForward => moved(fx, fy),
            Action::MoveBackward => moved(-fx, -fy),
            Action::ShiftLeft => moved(-rx, -ry),
            Action::ShiftRight => moved(rx, ry),
            Action::RotateLeft => State { heading: ((h + 1) % 4) as u8, ..*self },
            Action::RotateRight => State { heading: ((h + 3) % 4) as u8, ..*self },
        }
    }
}

/// Boxes whose bottom is below this height and top above `RUG_HEIGHT` block the agent.
pub const BLOCK_HEIGHT: f32 = 1.2;
/// Boxes no taller than this (rugs, shower trays' lips) are walked over.
pub const RUG_HEIGHT: f32 = 0.05;

/// Marks an unreachable state in distance tables and a blocked cell in component labels.
const UNREACHED: u32 = u32::MAX;

/// The free cells of a scene for an agent of a given radius: the navigation graph of §3.4.
#[derive(Clone, Debug)]
pub struct NavGrid {
    nx: usize,
    ny: usize,
    /// Free flag per cell, row-major (index `y * nx + x`).
    free: Vec<bool>,
}

impl NavGrid {
    /// Rasterises a scene: a cell is free when its centre lies in a room and a disc of
    /// `agent_radius` there overlaps no blocking box footprint (exact disc-rectangle distance).
    pub fn new(scene: &Scene, agent_radius: f32) -> NavGrid {
        // the small epsilon keeps 8.4 / 0.2 at 42 cells despite f32 rounding
        let nx = (scene.width / CELL + 1e-3).floor().max(0.0) as usize;
        let ny = (scene.depth / CELL + 1e-3).floor().max(0.0) as usize;
        let mut free = vec![false; nx * ny];
        for y in 0..ny {
            for x in 0..nx {
                let cx = (x as f32 + 0.5) * CELL;
                let cy = (y as f32 + 0.5) * CELL;
                free[y * nx + x] = scene.room_index(cx, cy) != NO_ROOM;
            }
        }
        let r = agent_radius.max(0.0);
        let r2 = r * r;
        if nx > 0 && ny > 0 {
            for b in scene.boxes.iter().filter(|b| b.min[2] < BLOCK_HEIGHT && b.max[2] > RUG_HEIGHT) {
                // cells whose centre is within r of the box along each axis
                let lo = |v: f32| (((v - r) / CELL - 0.5).floor().max(0.0)) as usize;
                let hi = |v: f32, n: usize| ((((v + r) / CELL - 0.5).ceil().max(0.0)) as usize).min(n - 1);
                let (x0, x1) = (lo(b.min[0]), hi(b.max[0], nx));
                let (y0, y1) = (lo(b.min[1]), hi(b.max[1], ny));
                for y in y0..=y1 {
                    let cy = (y as f32 + 0.5) * CELL;
                    let dy = (b.min[1] - cy).max(cy - b.max[1]).max(0.0);
                    for x in x0..=x1 {
                        let cx = (x as f32 + 0.5) * CELL;
                        let dx = (b.min[0] - cx).max(cx - b.max[0]).max(0.0);
                        if dx * dx + dy * dy < r2 {
                            free[y * nx + x] = false;
                        }
                    }
                }
            }
        }
        NavGrid { nx, ny, free }
    }

    /// A grid from explicit free flags (row-major, `y * nx + x`), for tests and hand-made maps.
    pub fn from_free(nx: usize, ny: usize, free: Vec<bool>) -> Option<NavGrid> {
        (free.len() == nx * ny).then_some(NavGrid { nx, ny, free })
    }

    /// Columns (x).
    pub fn nx(&self) -> usize {
        self.nx
    }

    /// Rows (y).
    pub fn ny(&self) -> usize {
        self.ny
    }

    /// The row-major index `y * nx + x` of a cell, if it is inside the grid.
    #[inline]
    pub fn cell_index(&self, x: i32, y: i32) -> Option<usize> {
        let (x, y) = (usize::try_from(x).ok()?, usize::try_from(y).ok()?);
        (x < self.nx && y < self.ny).then_some(y * self.nx + x)
    }

    /// Whether a cell is free; false outside the grid.
    #[inline]
    pub fn is_free(&self, x: i32, y: i32) -> bool {
        self.cell_index(x, y).is_some_and(|i| self.free[i])
    }

    /// The number of free cells.
    pub fn free_count(&self) -> usize {
        self.free.iter().filter(|&&f| f).count()
    }

    /// Applies an action: the next state and whether the move collided. A move into a blocked or
    /// outside cell leaves the agent where it was; rotations never collide.
    #[inline]
    pub fn step(&self, s: State, a: Action) -> (State, bool) {
        let next = s.apply(a);
        match a {
            Action::RotateLeft | Action::RotateRight => (next, false),
            _ if self.is_free(next.x, next.y) => (next, false),
            _ => (s, true),
        }
    }

    /// Every free cell times the 4 headings, in increasing `state_index` order.
    pub fn free_states(&self) -> impl Iterator<Item = State> + '_ {
        let nx = self.nx;
        self.free.iter().enumerate().filter(|(_, f)| **f).flat_map(move |(i, _)| {
            let (x, y) = ((i % nx) as i32, (i / nx) as i32);
            (0..4u8).map(move |heading| State { x, y, heading })
        })
    }

    /// The number of entries of a dense per-state table (`nx * ny * 4`).
    pub fn state_count(&self) -> usize {
        self.nx * self.ny * 4
    }

    /// A dense index over `nx * ny * 4` states (`cell_index * 4 + heading`), for per-state tables.
    #[inline]
    pub fn state_index(&self, s: State) -> Option<usize> {
        if s.heading >= 4 {
            return None;
        }
        self.cell_index(s.x, s.y).map(|c| c * 4 + usize::from(s.heading))
    }

    /// The state of a dense index (the inverse of `state_index`).
    pub fn state_at(&self, index: usize) -> Option<State> {
        (index < self.state_count()).then(|| {
            let c = index / 4;
            State { x: (c % self.nx) as i32, y: (c / self.nx) as i32, heading: (index % 4) as u8 }
        })
    }

    /// The 4-connected component label of every cell (row-major, `u32::MAX` for blocked cells) and
    /// the number of components. Labels count up in row-major order of each component's first cell.
    pub fn components(&self) -> (Vec<u32>, u32) {
        let mut label = vec![UNREACHED; self.free.len()];
        let mut count = 0u32;
        let mut queue = VecDeque::new();
        for start in 0..self.free.len() {
            if !self.free[start] || label[start] != UNREACHED {
                continue;
            }
            label[start] = count;
            queue.push_back(start);
            while let Some(i) = queue.pop_front() {
                let (x, y) = ((i % self.nx) as i32, (i / self.nx) as i32);
                for (dx, dy) in HEADING_STEP {
                    if let Some(j) = self.cell_index(x + dx, y + dy)
                        && self.free[j]
                        && label[j] == UNREACHED
                    {
                        label[j] = count;
                        queue.push_back(j);
                    }
                }
            }
            count += 1;
        }
        (label, count)
    }
}

/// Exact shortest paths (in actions) from every state to the nearest of a set of goal states.
#[derive(Clone, Debug)]
pub struct Oracle {
    /// Steps to the nearest goal per `state_index`, `u32::MAX` where no goal is reachable.
    dist: Vec<u32>,
    goals: Vec<State>,
    nx: usize,
    ny: usize,
}

impl Oracle {
    /// Breadth-first search over position x heading states from the goals. Every successful move or
    /// turn has an inverse action (forward/backward, shift left/right, rotate left/right), so the
    /// transition graph is symmetric and distances from the goals equal distances to them.
    /// Goals that are not free states are ignored.
    pub fn new(grid: &NavGrid, goals: &[State]) -> Oracle {
        let mut dist = vec![UNREACHED; grid.state_count()];
        let mut queue = VecDeque::new();
        let mut kept = Vec::new();
        for &g in goals {
            if let Some(i) = grid.state_index(g)
                && grid.is_free(g.x, g.y)
                && dist[i] == UNREACHED
            {
                dist[i] = 0;
                kept.push(g);
                queue.push_back(g);
            }
        }
        while let Some(s) = queue.pop_front() {
            let Some(d) = grid.state_index(s).map(|i| dist[i]) else { continue };
            for a in Action::ALL {
                let (n, collided) = grid.step(s, a);
                if collided {
                    continue;
                }
                if let Some(j) = grid.state_index(n)
                    && dist[j] == UNREACHED
                {
                    dist[j] = d + 1;
                    queue.push_back(n);
                }
            }
        }
        Oracle { dist, goals: kept, nx: grid.nx, ny: grid.ny }
    }

    /// The goal states (the free ones among those given, without repeats).
    pub fn goals(&self) -> &[State] {
        &self.goals
    }

    /// The minimal number of actions from `s` to a goal, or `None` if no goal is reachable.
    #[inline]
    pub fn distance(&self, s: State) -> Option<u32> {
        let (x, y) = (usize::try_from(s.x).ok()?, usize::try_from(s.y).ok()?);
        if x >= self.nx || y >= self.ny || s.heading >= 4 {
            return None;
        }
        Some(self.dist[(y * self.nx + x) * 4 + usize::from(s.heading)]).filter(|&d| d != UNREACHED)
    }

    /// Every action whose successor is one step closer to a goal (empty at a goal or where no
    /// goal is reachable).
    pub fn optimal_actions(&self, grid: &NavGrid, s: State) -> Vec<Action> {
        let Some(d) = self.distance(s).filter(|&d| d > 0) else { return Vec::new() };
        Action::ALL.into_iter().filter(|&a| self.distance(grid.step(s, a).0) == Some(d - 1)).collect()
    }

    /// A shortest action sequence from `s` to a goal (always taking the first optimal action),
    /// or `None` if no goal is reachable.
    pub fn path(&self, grid: &NavGrid, s: State) -> Option<Vec<Action>> {
        let d = self.distance(s)?;
        let mut path = Vec::with_capacity(d as usize);
        let mut cur = s;
        while self.distance(cur)? > 0 {
            let a = *self.optimal_actions(grid, cur).first()?;
            cur = grid.step(cur, a).0;
            path.push(a);
        }
        Some(path)
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
pub(crate) mod tests {
    use super::*;
    use crate::category::Category;
    use crate::house::{Door, HOUSE_FORMAT_VERSION, House, Material, Object, Pattern, Room, RoomType, Wall};
    use proptest::prelude::*;

    fn mat(c: u8) -> Material {
        Material { color: [c, c, c], pattern: Pattern::Plain, scale: 0.3 }
    }

    fn object(id: u32, category: Category, position: [f32; 2], size: [f32; 3], room: u32) -> Object {
        Object {
            id,
            category,
            position,
            elevation: 0.0,
            rotation: 0,
            size,
            color: category.base_color(),
            pattern: Pattern::Plain,
            room,
        }
    }

    /// Two 4 x 5 m rooms side by side (walls 0.1 m thick on the room edges), joined by a 0.9 m door
    /// at (4.2, 2.75); a sofa, a rug and a plant in room 0, a bed, a television and a microwave
    /// (elevated above the blocking height) in room 1.
    pub(crate) fn two_room_house(with_door: bool) -> House {
        let room = |id: u32, kind, x0: f32, x1: f32| Room {
            id,
            kind,
            min: [x0, 0.2],
            max: [x1, 5.2],
            floor: mat(150 + id as u8 * 20),
            wall: mat(200),
        };
        let wall = |a: [f32; 2], b: [f32; 2]| Wall { a, b, thickness: 0.1 };
        let mut microwave = object(5, Category::Microwave, [7.5, 1.0], [0.5, 0.4, 0.3], 1);
        microwave.elevation = 1.3;
        let mut sofa = object(0, Category::Sofa, [2.0, 4.4], [1.8, 0.8, 0.8], 0);
        sofa.rotation = 2;
        let house = House {
            version: HOUSE_FORMAT_VERSION,
            seed: None,
            width: 8.4,
            depth: 5.4,
            wall_height: 2.5,
            rooms: vec![room(0, RoomType::LivingRoom, 0.2, 4.2), room(1, RoomType::Bedroom, 4.2, 8.2)],
            walls: vec![
                wall([0.2, 0.2], [8.2, 0.2]),
                wall([0.2, 5.2], [8.2, 5.2]),
                wall([0.2, 0.2], [0.2, 5.2]),
                wall([8.2, 0.2], [8.2, 5.2]),
                wall([4.2, 0.2], [4.2, 5.2]),
            ],
            doors: if with_door {
                vec![Door { center: [4.2, 2.75], width: 0.9, height: 2.1, rooms: [0, 1] }]
            } else {
                Vec::new()
            },
            objects: vec![
                sofa,
                object(1, Category::Rug, [2.0, 2.0], [1.5, 1.0, 0.02], 0),
                object(2, Category::PottedPlant, [0.6, 0.6], [0.4, 0.4, 0.9], 0),
                object(3, Category::Bed, [6.5, 3.8], [1.4, 2.0, 0.6], 1),
                object(4, Category::Television, [6.5, 0.5], [1.0, 0.2, 0.6], 1),
                microwave,
            ],
        };
        house.validate().unwrap();
        house
    }

    pub(crate) fn grid_of(house: &House) -> NavGrid {
        NavGrid::new(&Scene::new(house), AGENT_RADIUS)
    }

    fn st(x: i32, y: i32, heading: u8) -> State {
        State { x, y, heading }
    }

    #[test]
    fn grid_blocks_walls_and_furniture_and_frees_open_floor() {
        let g = grid_of(&two_room_house(true));
        assert_eq!((g.nx(), g.ny()), (42, 27));
        // outer wall at x = 0.2 blocks the two cells beside it, the third is free
        assert!(!g.is_free(0, 10) && !g.is_free(1, 10) && g.is_free(2, 10));
        // partition wall at x = 4.2 (cells 20, 21) away from the door
        assert!(!g.is_free(20, 5) && !g.is_free(21, 5) && g.is_free(19, 5) && g.is_free(22, 5));
        // sofa and bed footprints
        assert!(!g.is_free(10, 22) && !g.is_free(32, 19));
        // a rug does not block, nor does a microwave hung above the blocking height
        assert!(g.is_free(10, 10) && g.is_free(9, 9));
        assert!(g.is_free(37, 4));
        // out of bounds
        assert!(!g.is_free(-1, 5) && !g.is_free(42, 5) && !g.is_free(5, 27));
        // plenty of open floor on both sides
        assert!(g.free_count() > 400, "{}", g.free_count());
    }

    #[test]
    fn door_opening_is_passable_and_a_wall_without_door_separates() {
        let g = grid_of(&two_room_house(true));
        for (x, y) in [(20, 13), (21, 13), (20, 14), (21, 14)] {
            assert!(g.is_free(x, y), "door cell ({x}, {y})");
        }
        // jambs narrow the 0.9 m opening to two free rows
        assert!(!g.is_free(20, 12) && !g.is_free(20, 15));
        let (labels, n) = g.components();
        assert_eq!(n, 1);
        assert_eq!(labels[g.cell_index(5, 5).unwrap()], labels[g.cell_index(30, 5).unwrap()]);
        assert_eq!(labels[g.cell_index(0, 0).unwrap()], u32::MAX);

        let g = grid_of(&two_room_house(false));
        assert!(!g.is_free(20, 13));
        let (labels, n) = g.components();
        assert_eq!(n, 2);
        let (a, b) = (labels[g.cell_index(5, 5).unwrap()], labels[g.cell_index(30, 5).unwrap()]);
        assert!(a != b && a < 2 && b < 2);
        let per_label = |l: u32| labels.iter().filter(|&&v| v == l).count();
        assert_eq!(per_label(a) + per_label(b), g.free_count());
    }

    #[test]
    fn actions_follow_the_conventions() {
        let g = grid_of(&two_room_house(true));
        let s = st(10, 10, 0);
        let expect = [
            (Action::MoveForward, st(11, 10, 0)),
            (Action::MoveBackward, st(9, 10, 0)),
            (Action::ShiftLeft, st(10, 11, 0)),
            (Action::ShiftRight, st(10, 9, 0)),
            (Action::RotateLeft, st(10, 10, 1)),
            (Action::RotateRight, st(10, 10, 3)),
        ];
        for (a, want) in expect {
            assert_eq!(g.step(s, a), (want, false), "{a:?}");
        }
        // heading 1 = +y: forward goes north, shift right goes east (heading 0)
        let s = st(10, 10, 1);
        assert_eq!(g.step(s, Action::MoveForward), (st(10, 11, 1), false));
        assert_eq!(g.step(s, Action::ShiftRight), (st(11, 10, 1), false));
        assert_eq!(g.step(s, Action::ShiftLeft), (st(9, 10, 1), false));
        assert_eq!(g.step(st(10, 10, 3), Action::RotateLeft), (st(10, 10, 0), false));
        assert_eq!(g.step(st(10, 10, 0), Action::RotateRight), (st(10, 10, 3), false));
        // a move into the west wall collides and stays; so does a shift into it
        let s = st(2, 10, 2);
        assert_eq!(g.step(s, Action::MoveForward), (s, true));
        assert_eq!(g.step(s, Action::MoveBackward), (st(3, 10, 2), false));
        let s = st(2, 10, 1);
        assert_eq!(g.step(s, Action::ShiftLeft), (s, true));
        assert_eq!(g.step(s, Action::RotateLeft), (st(2, 10, 2), false));
    }

    #[test]
    fn state_index_is_dense_and_free_states_ordered() {
        let g = grid_of(&two_room_house(true));
        let states: Vec<State> = g.free_states().collect();
        assert_eq!(states.len(), g.free_count() * 4);
        let idx: Vec<usize> = states.iter().map(|&s| g.state_index(s).unwrap()).collect();
        assert!(idx.windows(2).all(|w| w[0] < w[1]));
        for (&s, &i) in states.iter().zip(&idx) {
            assert!(i < g.state_count());
            assert_eq!(g.state_at(i), Some(s));
        }
        assert_eq!(g.state_index(st(0, 0, 4)), None);
        assert_eq!(g.state_index(st(-1, 0, 0)), None);
    }

    fn inverse(a: Action) -> Action {
        match a {
            Action::MoveForward => Action::MoveBackward,
            Action::MoveBackward => Action::MoveForward,
            Action::ShiftLeft => Action::ShiftRight,
            Action::ShiftRight => Action::ShiftLeft,
            Action::RotateLeft => Action::RotateRight,
            Action::RotateRight => Action::RotateLeft,
        }
    }

    #[test]
    fn transition_graph_is_symmetric() {
        for house in [two_room_house(true), two_room_house(false)] {
            let g = grid_of(&house);
            let mut moves = 0;
            let mut collisions = 0;
            for s in g.free_states() {
                for a in Action::ALL {
                    let (n, collided) = g.step(s, a);
                    if collided {
                        assert_eq!(n, s);
                        collisions += 1;
                        continue;
                    }
                    assert!(g.is_free(n.x, n.y));
                    assert_eq!(g.step(n, inverse(a)), (s, false), "{s:?} {a:?}");
                    moves += 1;
                }
            }
            assert!(moves > 1000 && collisions > 100, "{moves} {collisions}");
        }
    }

    /// Distances to the goal set by value iteration on the explicit forward graph (no symmetry assumed).
    fn brute_force(g: &NavGrid, goals: &[State]) -> Vec<Option<u32>> {
        let states: Vec<State> = g.free_states().collect();
        let mut d: Vec<Option<u32>> = states.iter().map(|s| goals.contains(s).then_some(0)).collect();
        let index = |s: State| states.binary_search_by_key(&g.state_index(s), |t| g.state_index(*t)).ok();
        let succ: Vec<Vec<usize>> =
            states.iter().map(|&s| Action::ALL.iter().filter_map(|&a| index(g.step(s, a).0)).collect()).collect();
        loop {
            let mut changed = false;
            for i in 0..states.len() {
                if let Some(best) = succ[i].iter().filter_map(|&j| d[j]).min().map(|m| m + 1)
                    && d[i].is_none_or(|v| best < v)
                {
                    d[i] = Some(best);
                    changed = true;
                }
            }
            if !changed {
                return d;
            }
        }
    }

    #[test]
    fn bfs_distances_equal_brute_force_on_houses() {
        for house in [two_room_house(true), two_room_house(false)] {
            let g = grid_of(&house);
            let goals = [st(30, 8, 1), st(30, 8, 2), st(33, 10, 0)];
            let o = Oracle::new(&g, &goals);
            assert_eq!(o.goals(), &goals);
            let bf = brute_force(&g, &goals);
            let mut reachable = 0;
            for (s, want) in g.free_states().zip(bf) {
                assert_eq!(o.distance(s), want, "{s:?}");
                reachable += usize::from(want.is_some());
            }
            // with the door every state reaches the goal; without it only room 1 does
            let all = g.free_count() * 4;
            let with_door = !house.doors.is_empty();
            assert!(reachable > 400 && (reachable == all) == with_door);
        }
    }

    #[test]
    fn oracle_ignores_blocked_goals_and_handles_no_goals() {
        let g = grid_of(&two_room_house(true));
        let o = Oracle::new(&g, &[st(0, 0, 0), st(-3, 2, 0)]);
        assert!(o.goals().is_empty());
        assert_eq!(o.distance(st(10, 10, 0)), None);
        assert!(o.optimal_actions(&g, st(10, 10, 0)).is_empty());
        assert_eq!(o.path(&g, st(10, 10, 0)), None);
        let o = Oracle::new(&g, &[st(10, 10, 0)]);
        assert_eq!(o.distance(st(10, 10, 0)), Some(0));
        assert!(o.optimal_actions(&g, st(10, 10, 0)).is_empty());
        assert_eq!(o.path(&g, st(10, 10, 0)), Some(Vec::new()));
        assert_eq!(o.distance(st(10, 10, 2)), Some(2));
        assert_eq!(o.distance(st(13, 10, 0)), Some(3));
        // one cell ahead along heading 1: shift right reaches the goal in one step
        assert_eq!(o.optimal_actions(&g, st(9, 10, 0)), vec![Action::MoveForward]);
        assert_eq!(o.optimal_actions(&g, st(10, 10, 1)), vec![Action::RotateRight]);
        assert_eq!(o.optimal_actions(&g, st(10, 10, 2)).len(), 2);
    }

    /// Checks the oracle's optimality claims at one state.
    fn check_state(g: &NavGrid, o: &Oracle, s: State) {
        let Some(d) = o.distance(s) else {
            assert_eq!(o.path(g, s), None);
            assert!(o.optimal_actions(g, s).is_empty());
            return;
        };
        let path = o.path(g, s).unwrap();
        assert_eq!(path.len(), d as usize);
        let end = path.iter().fold(s, |c, &a| g.step(c, a).0);
        assert!(o.goals().contains(&end));
        let optimal = o.optimal_actions(g, s);
        assert_eq!(optimal.is_empty(), d == 0);
        for a in Action::ALL {
            let nd = o.distance(g.step(s, a).0).expect("a neighbour of a reachable state is reachable");
            assert!(nd + 1 >= d, "{s:?} {a:?}: {nd} from {d}");
            assert!(nd <= d + 1);
            assert_eq!(optimal.contains(&a), d > 0 && nd == d - 1);
        }
    }

    fn random_grid(nx: usize, ny: usize, blocked: &[bool]) -> NavGrid {
        NavGrid::from_free(nx, ny, blocked.iter().map(|&b| !b).collect()).unwrap()
    }

    #[test]
    fn oracle_is_exact_on_generated_houses() {
        for seed in 0..3 {
            let house = crate::procgen::generate(seed);
            let g = grid_of(&house);
            let states: Vec<State> = g.free_states().collect();
            assert!(states.len() > 400, "seed {seed}: {} free states", states.len());
            for s in states.iter().step_by(7) {
                for a in Action::ALL {
                    let (n, collided) = g.step(*s, a);
                    assert!(collided || g.step(n, inverse(a)) == (*s, false));
                }
            }
            let goals = [states[states.len() / 3], states[states.len() / 2], states[states.len() - 1]];
            let o = Oracle::new(&g, &goals);
            if seed == 0 {
                for (s, want) in states.iter().zip(brute_force(&g, &goals)) {
                    assert_eq!(o.distance(*s), want, "{s:?}");
                }
            }
            let mut far = 0;
            for s in states.iter().step_by(5) {
                check_state(&g, &o, *s);
                far = far.max(o.distance(*s).unwrap_or(0));
            }
            assert!(far > 20, "seed {seed}: farthest {far}");
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn oracle_is_optimal_on_houses(
            with_door in any::<bool>(),
            goal_picks in prop::collection::vec(any::<prop::sample::Index>(), 1..6),
            start_picks in prop::collection::vec(any::<prop::sample::Index>(), 20),
        ) {
            let g = grid_of(&two_room_house(with_door));
            let states: Vec<State> = g.free_states().collect();
            let goals: Vec<State> = goal_picks.iter().map(|i| *i.get(&states)).collect();
            let o = Oracle::new(&g, &goals);
            for p in &start_picks {
                check_state(&g, &o, *p.get(&states));
            }
            for &goal in &goals {
                check_state(&g, &o, goal);
            }
        }

        #[test]
        fn oracle_matches_brute_force_on_random_grids(
            nx in 3usize..14,
            ny in 3usize..14,
            blocked in prop::collection::vec(prop::bool::weighted(0.3), 14 * 14),
            goal_picks in prop::collection::vec(any::<prop::sample::Index>(), 1..4),
        ) {
            let g = random_grid(nx, ny, &blocked[..nx * ny]);
            let states: Vec<State> = g.free_states().collect();
            prop_assume!(!states.is_empty());
            let goals: Vec<State> = goal_picks.iter().map(|i| *i.get(&states)).collect();
            let o = Oracle::new(&g, &goals);
            for (s, want) in states.iter().zip(brute_force(&g, &goals)) {
                prop_assert_eq!(o.distance(*s), want);
                check_state(&g, &o, *s);
            }
        }
    }
}
