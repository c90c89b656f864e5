//! In-memory sample sets, one per kind: flat u8 buffers laid out as the networks take them.

use cogmap_sim::nav::Action;

use crate::error::DatasetError;
use crate::kind::Kind;

/// The number of actions of the planner's labels (`Action::ALL`).
pub const NUM_ACTIONS: usize = Action::ALL.len();
/// Mapper label of an occupied cell (`cogmap_models::nets::mapper::OCCUPIED`).
pub const MAP_OCCUPIED: u8 = 0;
/// Mapper label of a free cell (`cogmap_models::nets::mapper::FREE`).
pub const MAP_FREE: u8 = 1;
/// The cross-views of a mapper sample, in order: front, right, back, left.
pub const VIEWS: usize = 4;
/// The planner's map scales (`cogmap_sim::topdown::SEMANTIC_SCALES`), largest first.
pub const SCALES: usize = 3;

/// Mapper samples: the 4 cross-view RGB images and the egocentric free-space map of each state.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct MapperSamples {
    /// The number of samples.
    pub n: usize,
    /// Side H = W of each view in pixels.
    pub image_size: usize,
    /// Side S of each map in cells.
    pub map_cells: usize,
    /// `n * 4 * 3 * H * W` RGB bytes, channel-first; views front, right, back, left (what
    /// `cogmap_models::nets::Mapper` takes after dividing by 255).
    pub views: Vec<u8>,
    /// `n * S * S` labels in the mapper's channel order: `MAP_OCCUPIED` (0) or `MAP_FREE` (1).
    /// Row 0 is the far edge ahead of the agent, column 0 its left (`cogmap_sim::topdown`).
    pub maps: Vec<u8>,
}

/// Segmenter samples: an RGB view and the class id of every pixel.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct SegmenterSamples {
    /// The number of samples.
    pub n: usize,
    /// Side H = W of each image in pixels.
    pub image_size: usize,
    /// `n * 3 * H * W` RGB bytes, channel-first.
    pub images: Vec<u8>,
    /// `n * H * W` class ids (`cogmap_sim::category`, below `num_classes()`).
    pub labels: Vec<u8>,
}

/// Planner samples: 3-scale egocentric semantic maps, a target, and the oracle's optimal actions.
#[derive(Clone, Debug, PartialEq, Eq, Default)]
pub struct PlannerSamples {
    /// The number of samples.
    pub n: usize,
    /// Classes C per map cell (`cogmap_sim::category::num_classes()`).
    pub classes: usize,
    /// Side S of each scale in cells.
    pub cells: usize,
    /// `n * 3 * C * S * S` multi-hot bytes in {0, 1}: scales 4, 2, 1 m (largest first), class axis
    /// before the spatial axes (what `PlannerInput.maps` wants after a cast).
    pub maps: Vec<u8>,
    /// `n` target class ids.
    pub targets: Vec<u8>,
    /// `n` action indices (`Action::index()`): one optimal action, chosen with the seed among the
    /// oracle's optimal ones.
    pub actions: Vec<u8>,
    /// `n * 6` bytes in {0, 1}: every optimal action of the state.
    pub optimal: Vec<u8>,
}

impl MapperSamples {
    /// Bytes of one sample's views.
    pub fn views_per_sample(&self) -> usize {
        VIEWS * 3 * self.image_size * self.image_size
    }

    /// Bytes of one sample's map.
    pub fn map_per_sample(&self) -> usize {
        self.map_cells * self.map_cells
    }

    /// Checks that the buffers match `n` and the sizes.
    pub fn validate(&self) -> Result<(), DatasetError> {
        check_len("mapper views", self.views.len(), self.n * self.views_per_sample())?;
        check_len("mapper maps", self.maps.len(), self.n * self.map_per_sample())?;
        check_max("mapper map label", &self.maps, MAP_FREE)
    }

    /// The samples at `indices`, in that order (for batches).
    pub fn select(&self, indices: &[usize]) -> Result<MapperSamples, DatasetError> {
        Ok(MapperSamples {
            n: indices.len(),
            image_size: self.image_size,
            map_cells: self.map_cells,
            views: gather(&self.views, self.views_per_sample(), self.n, indices)?,
            maps: gather(&self.maps, self.map_per_sample(), self.n, indices)?,
        })
    }
}

impl SegmenterSamples {
    /// Bytes of one sample's image.
    pub fn image_per_sample(&self) -> usize {
        3 * self.image_size * self.image_size
    }

    /// Bytes of one sample's labels.
    pub fn labels_per_sample(&self) -> usize {
        self.image_size * self.image_size
    }

    /// Checks that the buffers match `n` and the sizes, and that labels are class ids.
    pub fn validate(&self) -> Result<(), DatasetError> {
        check_len("segmenter images", self.images.len(), self.n * self.image_per_sample())?;
        check_len("segmenter labels", self.labels.len(), self.n * self.labels_per_sample())?;
        let classes = cogmap_sim::category::num_classes();
        check_max("segmenter class id", &self.labels, (classes - 1) as u8)
    }

    /// The samples at `indices`, in that order (for batches).
    pub fn select(&self, indices: &[usize]) -> Result<SegmenterSamples, DatasetError> {
        Ok(SegmenterSamples {
            n: indices.len(),
            image_size: self.image_size,
            images: gather(&self.images, self.image_per_sample(), self.n, indices)?,
            labels: gather(&self.labels, self.labels_per_sample(), self.n, indices)?,
        })
    }
}

impl PlannerSamples {
    /// Bytes of one sample's 3 maps.
    pub fn maps_per_sample(&self) -> usize {
        SCALES * self.classes * self.cells * self.cells
    }

    /// Checks that the buffers match `n` and the sizes, and that every label is in range.
    pub fn validate(&self) -> Result<(), DatasetError> {
        check_len("planner maps", self.maps.len(), self.n * self.maps_per_sample())?;
        check_len("planner targets", self.targets.len(), self.n)?;
        check_len("planner actions", self.actions.len(), self.n)?;
        check_len("planner optimal", self.optimal.len(), self.n * NUM_ACTIONS)?;
        check_max("planner map", &self.maps, 1)?;
        check_max("planner optimal flag", &self.optimal, 1)?;
        check_max("planner action", &self.actions, (NUM_ACTIONS - 1) as u8)?;
        if self.classes == 0 || self.classes > 256 {
            return Err(DatasetError::Incompatible(format!("planner classes {} must be 1..=256", self.classes)));
        }
        check_max("planner target", &self.targets, (self.classes - 1) as u8)?;
        for (i, (&a, flags)) in self.actions.iter().zip(self.optimal.chunks_exact(NUM_ACTIONS)).enumerate() {
            if flags[usize::from(a)] != 1 {
                return Err(DatasetError::Incompatible(format!(
                    "planner sample {i}: labelled action {a} is not among its optimal actions"
                )));
            }
        }
        Ok(())
    }

    /// The samples at `indices`, in that order (for batches).
    pub fn select(&self, indices: &[usize]) -> Result<PlannerSamples, DatasetError> {
        Ok(PlannerSamples {
            n: indices.len(),
            classes: self.classes,
            cells: self.cells,
            maps: gather(&self.maps, self.maps_per_sample(), self.n, indices)?,
            targets: gather(&self.targets, 1, self.n, indices)?,
            actions: gather(&self.actions, 1, self.n, indices)?,
            optimal: gather(&self.optimal, NUM_ACTIONS, self.n, indices)?,
        })
    }
}

fn check_len(what: &str, got: usize, want: usize) -> Result<(), DatasetError> {
    if got == want { Ok(()) } else { Err(DatasetError::Incompatible(format!("{what}: {got} bytes, expected {want}"))) }
}

fn check_max(what: &str, values: &[u8], max: u8) -> Result<(), DatasetError> {
    match values.iter().position(|&v| v > max) {
        None => Ok(()),
        Some(i) => Err(DatasetError::Incompatible(format!("{what} {} at byte {i} exceeds {max}", values[i]))),
    }
}

fn gather(data: &[u8], per: usize, n: usize, indices: &[usize]) -> Result<Vec<u8>, DatasetError> {
    let mut out = Vec::with_capacity(indices.len() * per);
    for &i in indices {
        if i >= n {
            return Err(DatasetError::Incompatible(format!("sample index {i} out of range (n = {n})")));
        }
        out.extend_from_slice(&data[i * per..(i + 1) * per]);
    }
    Ok(out)
}

/// The samples of any kind.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Samples {
    /// Mapper samples.
    Mapper(MapperSamples),
    /// Segmenter samples.
    Segmenter(SegmenterSamples),
    /// Planner samples.
    Planner(PlannerSamples),
}

impl Samples {
    /// The kind of the samples.
    pub fn kind(&self) -> Kind {
        match self {
            Samples::Mapper(_) => Kind::Mapper,
            Samples::Segmenter(_) => Kind::Segmenter,
            Samples::Planner(_) => Kind::Planner,
        }
    }

    /// The number of samples.
    pub fn len(&self) -> usize {
        match self {
            Samples::Mapper(s) => s.n,
            Samples::Segmenter(s) => s.n,
            Samples::Planner(s) => s.n,
        }
    }

    /// Whether there are no samples.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Checks the buffers against `n`, the sizes and the label ranges.
    pub fn validate(&self) -> Result<(), DatasetError> {
        match self {
            Samples::Mapper(s) => s.validate(),
            Samples::Segmenter(s) => s.validate(),
            Samples::Planner(s) => s.validate(),
        }
    }

    /// The samples at `indices`, in that order (for batches and held-out splits).
    pub fn select(&self, indices: &[usize]) -> Result<Samples, DatasetError> {
        Ok(match self {
            Samples::Mapper(s) => Samples::Mapper(s.select(indices)?),
            Samples::Segmenter(s) => Samples::Segmenter(s.select(indices)?),
            Samples::Planner(s) => Samples::Planner(s.select(indices)?),
        })
    }

    /// The mapper samples, or an error naming the actual kind.
    pub fn into_mapper(self) -> Result<MapperSamples, DatasetError> {
        match self {
            Samples::Mapper(s) => Ok(s),
            other => Err(wrong_kind(Kind::Mapper, other.kind())),
        }
    }

    /// The segmenter samples, or an error naming the actual kind.
    pub fn into_segmenter(self) -> Result<SegmenterSamples, DatasetError> {
        match self {
            Samples::Segmenter(s) => Ok(s),
            other => Err(wrong_kind(Kind::Segmenter, other.kind())),
        }
    }

    /// The planner samples, or an error naming the actual kind.
    pub fn into_planner(self) -> Result<PlannerSamples, DatasetError> {
        match self {
            Samples::Planner(s) => Ok(s),
            other => Err(wrong_kind(Kind::Planner, other.kind())),
        }
    }

    /// Joins sample sets of one kind and equal sizes, in order. At least one part is needed (it
    /// fixes the kind and sizes).
    pub fn concat(parts: Vec<Samples>) -> Result<Samples, DatasetError> {
        let mut parts = parts.into_iter();
        let Some(mut acc) = parts.next() else {
            return Err(DatasetError::Incompatible("nothing to concatenate (no parts)".into()));
        };
        for part in parts {
            match (&mut acc, part) {
                (Samples::Mapper(a), Samples::Mapper(b)) => {
                    if (a.image_size, a.map_cells) != (b.image_size, b.map_cells) {
                        return Err(DatasetError::Incompatible(format!(
                            "mapper sizes differ: images {} vs {}, maps {} vs {}",
                            a.image_size, b.image_size, a.map_cells, b.map_cells
                        )));
                    }
                    a.n += b.n;
                    a.views.extend_from_slice(&b.views);
                    a.maps.extend_from_slice(&b.maps);
                }
                (Samples::Segmenter(a), Samples::Segmenter(b)) => {
                    if a.image_size != b.image_size {
                        return Err(DatasetError::Incompatible(format!(
                            "segmenter image sizes differ: {} vs {}",
                            a.image_size, b.image_size
                        )));
                    }
                    a.n += b.n;
                    a.images.extend_from_slice(&b.images);
                    a.labels.extend_from_slice(&b.labels);
                }
                (Samples::Planner(a), Samples::Planner(b)) => {
                    if (a.classes, a.cells) != (b.classes, b.cells) {
                        return Err(DatasetError::Incompatible(format!(
                            "planner sizes differ: classes {} vs {}, cells {} vs {}",
                            a.classes, b.classes, a.cells, b.cells
                        )));
                    }
                    a.n += b.n;
                    a.maps.extend_from_slice(&b.maps);
                    a.targets.extend_from_slice(&b.targets);
                    a.actions.extend_from_slice(&b.actions);
                    a.optimal.extend_from_slice(&b.optimal);
                }
                (a, b) => {
                    return Err(DatasetError::Incompatible(format!(
                        "cannot join {} samples with {} samples",
                        a.kind(),
                        b.kind()
                    )));
                }
            }
        }
        Ok(acc)
    }
}

fn wrong_kind(want: Kind, got: Kind) -> DatasetError {
    DatasetError::Incompatible(format!("expected {want} samples, got {got} samples"))
}
