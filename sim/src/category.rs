//! Semantic classes: the structural classes (wall, floor, ceiling, door) and the object categories,
//! with their display colours and box-union shapes.

use serde::{Deserialize, Serialize};

/// A semantic class id as it appears in segmentation images and semantic maps.
pub type ClassId = u8;

/// Nothing (never rendered inside a closed house; used for "no object" in maps).
pub const CLASS_NONE: ClassId = 0;
/// Walls, including the lintels above doors.
pub const CLASS_WALL: ClassId = 1;
/// Floors of every room.
pub const CLASS_FLOOR: ClassId = 2;
/// Ceilings.
pub const CLASS_CEILING: ClassId = 3;
/// Door leaves and frames.
pub const CLASS_DOOR: ClassId = 4;
/// The class id of the first object category.
pub const FIRST_OBJECT_CLASS: ClassId = 5;

macro_rules! categories {
    ($( $variant:ident = $name:literal, $color:expr; )*) => {
        /// An object category. Its class id is `FIRST_OBJECT_CLASS + index`.
        #[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
        #[serde(rename_all = "snake_case")]
        pub enum Category { $( $variant, )* }

        impl Category {
            /// Every category, in class-id order.
            pub const ALL: &'static [Category] = &[ $( Category::$variant, )* ];

            /// The snake_case name used in JSON, on the wire and on the command line.
            pub fn name(self) -> &'static str {
                match self { $( Category::$variant => $name, )* }
            }

            /// The base colour of the category; instances vary around it.
            pub fn base_color(self) -> [u8; 3] {
                match self { $( Category::$variant => $color, )* }
            }
        }
    };
}

categories! {
    Sofa = "sofa", [150, 70, 60];
    Armchair = "armchair", [170, 95, 70];
    Television = "television", [30, 30, 36];
    TvStand = "tv_stand", [110, 85, 60];
    CoffeeTable = "coffee_table", [140, 100, 60];
    Bed = "bed", [200, 190, 170];
    Nightstand = "nightstand", [120, 80, 50];
    Wardrobe = "wardrobe", [150, 110, 75];
    Dresser = "dresser", [135, 95, 65];
    Desk = "desk", [160, 125, 85];
    OfficeChair = "office_chair", [45, 50, 70];
    Bookshelf = "bookshelf", [115, 75, 45];
    Toilet = "toilet", [235, 235, 230];
    Sink = "sink", [215, 220, 225];
    Bathtub = "bathtub", [225, 228, 232];
    Shower = "shower", [180, 200, 210];
    Refrigerator = "refrigerator", [205, 210, 215];
    Stove = "stove", [70, 70, 75];
    KitchenCabinet = "kitchen_cabinet", [180, 160, 130];
    DiningTable = "dining_table", [125, 85, 55];
    DiningChair = "dining_chair", [100, 70, 45];
    PottedPlant = "potted_plant", [60, 130, 55];
    FloorLamp = "floor_lamp", [220, 200, 140];
    WashingMachine = "washing_machine", [230, 232, 235];
    SideTable = "side_table", [130, 90, 60];
    Piano = "piano", [25, 22, 20];
    ShoeRack = "shoe_rack", [95, 80, 70];
    CoatRack = "coat_rack", [80, 60, 45];
    Rug = "rug", [160, 60, 80];
    TrashCan = "trash_can", [110, 115, 110];
    Microwave = "microwave", [60, 60, 65];
    Monitor = "monitor", [35, 35, 40];
    LaundryBasket = "laundry_basket", [190, 170, 120];
    TowelRack = "towel_rack", [170, 175, 180];
}

/// An axis-aligned box in an object's unit cube: coordinates in [0, 1] along local x (width),
/// y (depth, +y is the object's front) and z (height).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct UnitBox {
    /// Lower corner.
    pub min: [f32; 3],
    /// Upper corner.
    pub max: [f32; 3],
}

macro_rules! ub {
    ($min:expr, $max:expr) => {
        UnitBox { min: $min, max: $max }
    };
}

const WHOLE: &[UnitBox] = &[ub!([0.0, 0.0, 0.0], [1.0, 1.0, 1.0])];

impl Category {
    /// The class id of this category in segmentation images.
    pub fn class_id(self) -> ClassId {
        FIRST_OBJECT_CLASS + self as u8
    }

    /// The category of an object class id, if it is one.
    pub fn from_class_id(id: ClassId) -> Option<Category> {
        id.checked_sub(FIRST_OBJECT_CLASS).and_then(|i| Category::ALL.get(usize::from(i)).copied())
    }

    /// Parses a snake_case category name.
    pub fn from_name(name: &str) -> Option<Category> {
        Category::ALL.iter().copied().find(|c| c.name() == name)
    }

    /// The shape of the category as a union of boxes in the unit cube (scaled by an object's size).
    pub fn parts(self) -> &'static [UnitBox] {
        use Category::*;
        match self {
            // seat, back along the rear (local -y), two arms
            Sofa | Armchair => &[
                ub!([0.0, 0.0, 0.0], [1.0, 1.0, 0.5]),
                ub!([0.0, 0.0, 0.5], [1.0, 0.25, 1.0]),
                ub!([0.0, 0.25, 0.5], [0.12, 1.0, 0.72]),
                ub!([0.88, 0.25, 0.5], [1.0, 1.0, 0.72]),
            ],
            // thin screen on a small foot
            Television | Monitor => &[ub!([0.4, 0.2, 0.0], [0.6, 0.8, 0.12]), ub!([0.0, 0.35, 0.12], [1.0, 0.65, 1.0])],
            // top and four legs
            CoffeeTable | DiningTable | Desk | SideTable => &[
                ub!([0.0, 0.0, 0.88], [1.0, 1.0, 1.0]),
                ub!([0.02, 0.02, 0.0], [0.1, 0.1, 0.88]),
                ub!([0.9, 0.02, 0.0], [0.98, 0.1, 0.88]),
                ub!([0.02, 0.9, 0.0], [0.1, 0.98, 0.88]),
                ub!([0.9, 0.9, 0.0], [0.98, 0.98, 0.88]),
            ],
            // frame, mattress and headboard along the rear
            Bed => &[
                ub!([0.0, 0.0, 0.0], [1.0, 1.0, 0.45]),
                ub!([0.03, 0.1, 0.45], [0.97, 0.98, 0.6]),
                ub!([0.0, 0.0, 0.45], [1.0, 0.08, 1.0]),
            ],
            // seat on legs with a back along the rear
            DiningChair | OfficeChair => &[
                ub!([0.42, 0.42, 0.0], [0.58, 0.58, 0.47]),
                ub!([0.0, 0.0, 0.47], [1.0, 1.0, 0.55]),
                ub!([0.0, 0.0, 0.55], [1.0, 0.12, 1.0]),
            ],
            // open shelves: sides, back and three boards
            Bookshelf | ShoeRack => &[
                ub!([0.0, 0.0, 0.0], [0.06, 1.0, 1.0]),
                ub!([0.94, 0.0, 0.0], [1.0, 1.0, 1.0]),
                ub!([0.0, 0.0, 0.0], [1.0, 0.1, 1.0]),
                ub!([0.06, 0.1, 0.0], [0.94, 1.0, 0.05]),
                ub!([0.06, 0.1, 0.33], [0.94, 1.0, 0.37]),
                ub!([0.06, 0.1, 0.64], [0.94, 1.0, 0.68]),
                ub!([0.0, 0.0, 0.95], [1.0, 1.0, 1.0]),
            ],
            // bowl, tank along the rear
            Toilet => &[ub!([0.2, 0.3, 0.0], [0.8, 1.0, 0.5]), ub!([0.0, 0.0, 0.0], [1.0, 0.3, 1.0])],
            // basin on a pedestal
            Sink => &[ub!([0.35, 0.2, 0.0], [0.65, 0.6, 0.75]), ub!([0.0, 0.0, 0.75], [1.0, 1.0, 1.0])],
            // tub walls around an open basin
            Bathtub => &[
                ub!([0.0, 0.0, 0.0], [1.0, 1.0, 0.2]),
                ub!([0.0, 0.0, 0.2], [1.0, 0.12, 1.0]),
                ub!([0.0, 0.88, 0.2], [1.0, 1.0, 1.0]),
                ub!([0.0, 0.12, 0.2], [0.08, 0.88, 1.0]),
                ub!([0.92, 0.12, 0.2], [1.0, 0.88, 1.0]),
            ],
            // tray, two glass sides and a head
            Shower => &[
                ub!([0.0, 0.0, 0.0], [1.0, 1.0, 0.05]),
                ub!([0.0, 0.0, 0.05], [0.04, 1.0, 1.0]),
                ub!([0.0, 0.0, 0.05], [1.0, 0.04, 1.0]),
                ub!([0.4, 0.0, 0.9], [0.6, 0.3, 0.95]),
            ],
            // base cabinets with a worktop and upper cabinets
            KitchenCabinet => &[
                ub!([0.0, 0.0, 0.0], [1.0, 1.0, 0.36]),
                ub!([0.0, 0.0, 0.36], [1.0, 1.0, 0.38]),
                ub!([0.0, 0.0, 0.62], [1.0, 0.55, 1.0]),
            ],
            // pot and foliage
            PottedPlant => &[ub!([0.25, 0.25, 0.0], [0.75, 0.75, 0.3]), ub!([0.0, 0.0, 0.3], [1.0, 1.0, 1.0])],
            // base, pole, shade
            FloorLamp | CoatRack => &[
                ub!([0.2, 0.2, 0.0], [0.8, 0.8, 0.04]),
                ub!([0.42, 0.42, 0.04], [0.58, 0.58, 0.8]),
                ub!([0.0, 0.0, 0.8], [1.0, 1.0, 1.0]),
            ],
            // a frame of two posts and bars
            TowelRack => &[
                ub!([0.0, 0.0, 0.0], [0.1, 1.0, 1.0]),
                ub!([0.9, 0.0, 0.0], [1.0, 1.0, 1.0]),
                ub!([0.1, 0.4, 0.55], [0.9, 0.6, 0.62]),
                ub!([0.1, 0.4, 0.9], [0.9, 0.6, 0.97]),
            ],
            // body and lid of an open-topped basket
            TrashCan | LaundryBasket => &[
                ub!([0.0, 0.0, 0.0], [1.0, 1.0, 0.1]),
                ub!([0.0, 0.0, 0.1], [0.1, 1.0, 1.0]),
                ub!([0.9, 0.0, 0.1], [1.0, 1.0, 1.0]),
                ub!([0.1, 0.0, 0.1], [0.9, 0.1, 1.0]),
                ub!([0.1, 0.9, 0.1], [0.9, 1.0, 1.0]),
            ],
            // cabinet body with a keyboard shelf
            Piano => &[
                ub!([0.0, 0.0, 0.0], [1.0, 0.55, 1.0]),
                ub!([0.0, 0.55, 0.55], [1.0, 1.0, 0.68]),
                ub!([0.05, 0.55, 0.0], [0.1, 1.0, 0.55]),
                ub!([0.9, 0.55, 0.0], [0.95, 1.0, 0.55]),
            ],
            TvStand | Nightstand | Wardrobe | Dresser | Refrigerator | Stove | WashingMachine | Rug | Microwave => {
                WHOLE
            }
        }
    }
}

/// The number of semantic classes: the structural ones plus every object category.
pub fn num_classes() -> usize {
    usize::from(FIRST_OBJECT_CLASS) + Category::ALL.len()
}

/// The name of a class id ("none", "wall", "floor", "ceiling", "door" or a category name).
pub fn class_name(id: ClassId) -> &'static str {
    match id {
        CLASS_NONE => "none",
        CLASS_WALL => "wall",
        CLASS_FLOOR => "floor",
        CLASS_CEILING => "ceiling",
        CLASS_DOOR => "door",
        _ => Category::from_class_id(id).map_or("unknown", Category::name),
    }
}

/// A distinct display colour for a class id, for segmentation pictures.
pub fn class_color(id: ClassId) -> [u8; 3] {
    match id {
        CLASS_NONE => [0, 0, 0],
        CLASS_WALL => [200, 200, 200],
        CLASS_FLOOR => [120, 120, 120],
        CLASS_CEILING => [240, 240, 240],
        CLASS_DOOR => [230, 160, 40],
        _ => {
            // golden-angle hues, so that neighbouring ids differ strongly
            let h = (f32::from(id) * 137.508).rem_euclid(360.0) / 60.0;
            let x = 1.0 - ((h % 2.0) - 1.0).abs();
            let (r, g, b) = match h as u32 {
                0 => (1.0, x, 0.0),
                1 => (x, 1.0, 0.0),
                2 => (0.0, 1.0, x),
                3 => (0.0, x, 1.0),
                4 => (x, 0.0, 1.0),
                _ => (1.0, 0.0, x),
            };
            let s = |v: f32| (40.0 + v * 200.0) as u8;
            [s(r), s(g), s(b)]
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn at_least_thirty_categories_with_round_trip_ids_and_names() {
        assert!(Category::ALL.len() >= 30);
        for &c in Category::ALL {
            assert_eq!(Category::from_class_id(c.class_id()), Some(c));
            assert_eq!(Category::from_name(c.name()), Some(c));
            for p in c.parts() {
                for k in 0..3 {
                    assert!(0.0 <= p.min[k] && p.min[k] < p.max[k] && p.max[k] <= 1.0, "{c:?}");
                }
            }
        }
        assert_eq!(Category::from_class_id(CLASS_DOOR), None);
        assert_eq!(num_classes(), 5 + Category::ALL.len());
    }
}
