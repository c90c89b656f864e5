//! The thesis's discrete navigation setting (§3.4): a 0.2 m grid, 4 headings and 6 actions.

use serde::{Deserialize, Serialize};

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
