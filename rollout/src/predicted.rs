//! Predicted representations (thesis chapter 3): the policy's planes made by the frozen,
//! pre-trained mapper and segmenter from the RGB cross-views instead of from the simulator's
//! ground truth. The actor (in-process or env-server environments) and the evaluation build them
//! here, so a policy trained on predicted planes is evaluated on the same ones.
//!
//! For the `Ours` policy: `map` = the mapper's arg-max over (occupied, free) of the 4 cross-views,
//! 1 = free, resampled (nearest cell centre) from the mapper's map to the policy's `map_size` cells
//! over [`PlaneSpec::map_extent`] metres (the policy's window must lie inside the mapper's); `mask` =
//! 1 where the segmenter's arg-max class of the front view is the target's class. Inference only
//! (batch norms use their running statistics), one batched forward pass of each network per call.
//!
//! The networks are frozen and the simulator deterministic, so the same cross-views always give the
//! same prediction, and agents keep coming back to the same states (a house has a few thousand).
//! A [`Predictor`] therefore remembers its last predictions by a hash of the views' bytes and runs
//! the networks only on views it has not seen. Inference was the predicted runs' bottleneck: a
//! setting-1 run made 121 frames/s against 1,600 on ground truth; with the memo it reaches
//! 1,600-1,700 within 70 s, as the house's states fill it.

use std::collections::{HashMap, VecDeque};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use candle_core::{Device, Tensor};
use cogmap_models::nets::mapper::FREE;
use cogmap_models::nets::{Mapper, Model, NetError, Network, PolicyConfig, PolicyVariant, Segmenter};
use cogmap_sim::category::num_classes;
use cogmap_sim::episode::Env;
use cogmap_sim::render::Frame;
use serde::{Deserialize, Serialize};

use crate::obs::PlaneSpec;
use xxhash_rust::xxh64::xxh64;

/// Predictions a [`Predictor`] remembers by default: the states of a few houses (setting 2 trains
/// in 4). About 5 KB each at the thesis's sizes, so about 340 MB when full.
pub const MEMO_ENTRIES: usize = 65_536;

/// What the networks said about one set of cross-views: the resampled map (1 = free) and the
/// segmenter's class of every front-view pixel.
#[derive(Debug)]
struct Prediction {
    free: Vec<u8>,
    classes: Vec<u8>,
}

/// A bounded memo of predictions by the xxh64 of the views' RGB bytes; the oldest goes first.
#[derive(Debug, Default)]
struct Memo {
    capacity: usize,
    entries: HashMap<u64, Arc<Prediction>>,
    order: VecDeque<u64>,
    hits: u64,
    misses: u64,
}

impl Memo {
    fn get(&mut self, key: u64) -> Option<Arc<Prediction>> {
        let found = self.entries.get(&key).cloned();
        if found.is_some() {
            self.hits += 1;
        } else {
            self.misses += 1;
        }
        found
    }

    fn insert(&mut self, key: u64, p: Arc<Prediction>) {
        if self.capacity == 0 || self.entries.insert(key, p).is_some() {
            return;
        }
        self.order.push_back(key);
        while self.entries.len() > self.capacity {
            match self.order.pop_front() {
                Some(old) => {
                    self.entries.remove(&old);
                }
                None => break,
            }
        }
    }
}

/// How often a [`Predictor`] found its prediction remembered.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MemoStats {
    /// Views whose prediction was remembered.
    pub hits: u64,
    /// Views the networks ran on.
    pub misses: u64,
    /// Predictions remembered now.
    pub entries: usize,
}

/// Cross-views per observation, in the env-server's order: front, right, back, left.
pub const VIEWS: usize = 4;

/// Relative tolerance when comparing map extents (they are written as decimal metres).
const EXTENT_TOLERANCE: f64 = 1e-4;

/// Where the frozen networks' checkpoints are (as `cogmap pretrain mapper|segmenter --out DIR`
/// writes them: `DIR/checkpoint.safetensors`, configuration included; optimizer state ignored).
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PredictorPaths {
    /// The mapper's checkpoint.
    pub mapper: PathBuf,
    /// The segmenter's checkpoint.
    pub segmenter: PathBuf,
}

impl PredictorPaths {
    /// The pair that `mapper` and `segmenter` name, if both are given (command lines take them
    /// as two options that need each other).
    pub fn pair(mapper: Option<PathBuf>, segmenter: Option<PathBuf>) -> Option<Self> {
        Some(Self { mapper: mapper?, segmenter: segmenter? })
    }
}

/// Why predicted planes could not be made.
#[derive(Debug, thiserror::Error)]
pub enum PredictError {
    /// A checkpoint could not be read or is not a network of the right kind.
    #[error("loading the {net} checkpoint {}: {cause}", path.display())]
    Load {
        /// "mapper" or "segmenter".
        net: &'static str,
        /// The file.
        path: PathBuf,
        /// What went wrong (boxed: it is large; in the message, not a separate source, so that
        /// error chains do not repeat it).
        cause: Box<NetError>,
    },
    /// Predicted planes exist for the `Ours` policy only.
    #[error("predicted representations feed the `ours` policy (free-space map + target mask); this policy is {0:?}")]
    Variant(PolicyVariant),
    /// The mapper does not take 4 cross-views.
    #[error("the mapper {} takes {views} views; the environments render {VIEWS} cross-views", path.display())]
    Views {
        /// The mapper's checkpoint.
        path: PathBuf,
        /// Its views.
        views: usize,
    },
    /// The mapper's views are not the policy's image size (the environments render one size).
    #[error(
        "the mapper {} takes {mapper} x {mapper} views but the policy's images (the rendered views) are \
         {policy} x {policy}",
        path.display()
    )]
    ImageSize {
        /// The mapper's checkpoint.
        path: PathBuf,
        /// The mapper's image side.
        mapper: usize,
        /// The policy's image side.
        policy: usize,
    },
    /// The policy's map covers more ground than the mapper's.
    #[error(
        "the policy's map covers {policy} m but the mapper {} predicts only {mapper} m: the cells outside are unknown \
         (use a policy map extent up to the mapper's)",
        path.display()
    )]
    MapExtent {
        /// The mapper's checkpoint.
        path: PathBuf,
        /// The mapper's extent in metres.
        mapper: f32,
        /// The policy's extent in metres.
        policy: f32,
    },
    /// The segmenter's classes are not the simulator's.
    #[error("the segmenter {} predicts {found} classes; the simulator has {expected}", path.display())]
    Classes {
        /// The segmenter's checkpoint.
        path: PathBuf,
        /// Its classes.
        found: usize,
        /// The simulator's classes.
        expected: usize,
    },
    /// A network cannot run on the policy's sizes (its forward pass refused a dry run).
    #[error("the {net} {} cannot take {side} x {side} images: {reason}", path.display())]
    Unsupported {
        /// "mapper" or "segmenter".
        net: &'static str,
        /// Its checkpoint.
        path: PathBuf,
        /// The image side.
        side: usize,
        /// The network's refusal.
        reason: String,
    },
    /// The map spec is invalid.
    #[error("predicted map: {0}")]
    Config(String),
    /// An observation's views do not have the expected size.
    #[error("observation {index}: {found} RGB bytes, expected {expected} ({VIEWS} views of {side} x {side} x 3)")]
    Input {
        /// Position of the observation in the batch.
        index: usize,
        /// Bytes found.
        found: usize,
        /// Bytes expected.
        expected: usize,
        /// The view side.
        side: usize,
    },
    /// A forward pass failed.
    #[error("predicting the planes: {0}")]
    Candle(#[from] candle_core::Error),
}

/// One environment's input to the [`Predictor`]: its 4 RGB cross-views (front, right, back, left;
/// each `side * side * 3` interleaved bytes, as `Frame::rgb` and the env-server's `rgb` carry them)
/// and the class id of its target.
#[derive(Clone, Copy, Debug)]
pub struct ViewsRef<'a> {
    /// RGB of the 4 views, concatenated.
    pub rgb: &'a [u8],
    /// The target's class id (the episode's target category).
    pub target: u8,
}

/// The frozen mapper and segmenter, shaped for one policy.
pub struct Predictor {
    mapper: Model<Mapper>,
    segmenter: Model<Segmenter>,
    paths: PredictorPaths,
    side: usize,
    map_size: usize,
    /// Mapper row (and column) of each policy row (and column).
    resample: Vec<usize>,
    mapper_size: usize,
    device: Device,
    memo: Mutex<Memo>,
}

impl std::fmt::Debug for Predictor {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Predictor")
            .field("paths", &self.paths)
            .field("side", &self.side)
            .field("map_size", &self.map_size)
            .field("mapper_size", &self.mapper_size)
            .finish_non_exhaustive()
    }
}

impl Predictor {
    /// Loads both checkpoints (configurations from the files) and checks that they can make
    /// `policy`'s planes as `obs` describes them; every refusal names the file.
    pub fn load(paths: &PredictorPaths, policy: &PolicyConfig, obs: &PlaneSpec) -> Result<Self, PredictError> {
        let device = Device::Cpu;
        if policy.variant != PolicyVariant::Ours {
            return Err(PredictError::Variant(policy.variant));
        }
        let mapper = load_net::<Mapper>("mapper", &paths.mapper, &device)?;
        let segmenter = load_net::<Segmenter>("segmenter", &paths.segmenter, &device)?;
        Self::new(mapper, segmenter, paths.clone(), policy, obs)
    }

    /// A predictor over already-built networks (`paths` only name them in errors and logs).
    pub fn new(
        mapper: Model<Mapper>,
        segmenter: Model<Segmenter>,
        paths: PredictorPaths,
        policy: &PolicyConfig,
        obs: &PlaneSpec,
    ) -> Result<Self, PredictError> {
        if policy.variant != PolicyVariant::Ours {
            return Err(PredictError::Variant(policy.variant));
        }
        let side = policy.image_size;
        let m = mapper.net.config().clone();
        if m.views != VIEWS {
            return Err(PredictError::Views { path: paths.mapper.clone(), views: m.views });
        }
        if m.image_size != side {
            return Err(PredictError::ImageSize { path: paths.mapper.clone(), mapper: m.image_size, policy: side });
        }
        let classes = segmenter.net.config().num_classes;
        if classes != num_classes() {
            return Err(PredictError::Classes {
                path: paths.segmenter.clone(),
                found: classes,
                expected: num_classes(),
            });
        }
        let (pe, me) = (f64::from(obs.map_extent), f64::from(m.map_extent_m));
        if !(pe.is_finite() && pe > 0.0) || policy.map_size == 0 {
            return Err(PredictError::Config(format!(
                "the policy's map must have a positive extent and size, not {} cells over {pe} m",
                policy.map_size
            )));
        }
        if !(me.is_finite() && me > 0.0) || pe > me * (1.0 + EXTENT_TOLERANCE) {
            return Err(PredictError::MapExtent {
                path: paths.mapper.clone(),
                mapper: m.map_extent_m,
                policy: obs.map_extent,
            });
        }
        let resample = resample_table(policy.map_size, pe, m.map_size, me);
        let device = Device::Cpu;
        let me = Self {
            mapper,
            segmenter,
            paths,
            side,
            map_size: policy.map_size,
            resample,
            mapper_size: m.map_size,
            device,
            memo: Mutex::new(Memo { capacity: MEMO_ENTRIES, ..Memo::default() }),
        };
        me.dry_run()?;
        Ok(me)
    }

    /// The checkpoints.
    pub fn paths(&self) -> &PredictorPaths {
        &self.paths
    }

    /// Remembers at most `entries` predictions ([`MEMO_ENTRIES`] by default; 0: none), forgetting
    /// the ones it has.
    pub fn with_memo(self, entries: usize) -> Self {
        if let Ok(mut m) = self.memo.lock() {
            *m = Memo { capacity: entries, ..Memo::default() };
        }
        self
    }

    /// The memo's hits and misses so far.
    pub fn memo_stats(&self) -> MemoStats {
        self.memo.lock().map_or_else(
            |_| MemoStats::default(),
            |m| MemoStats { hits: m.hits, misses: m.misses, entries: m.entries.len() },
        )
    }

    /// Runs both networks once on black views so that size problems show at load time.
    fn dry_run(&self) -> Result<(), PredictError> {
        let s = self.side;
        let zeros = |shape: &[usize]| Tensor::zeros(shape, candle_core::DType::F32, &self.device);
        let unsupported = |net: &'static str, path: &Path, e: candle_core::Error| PredictError::Unsupported {
            net,
            path: path.to_path_buf(),
            side: s,
            reason: e.to_string(),
        };
        self.mapper
            .net
            .forward_t(&zeros(&[1, VIEWS, 3, s, s])?, false)
            .map_err(|e| unsupported("mapper", &self.paths.mapper, e))?;
        self.segmenter
            .net
            .forward_t(&zeros(&[1, 3, s, s])?, false)
            .map_err(|e| unsupported("segmenter", &self.paths.segmenter, e))?;
        Ok(())
    }

    /// The policy's planes (`map`, `mask`; each `Vec` of S * S values in {0, 1}) of each
    /// environment's views: remembered ones from the memo, the others with one batched forward
    /// pass of each network.
    pub fn predict(&self, batch: &[ViewsRef<'_>]) -> Result<Vec<Vec<Vec<f32>>>, PredictError> {
        let s = self.side;
        let (hw, view) = (s * s, 3 * s * s);
        for (index, v) in batch.iter().enumerate() {
            if v.rgb.len() != VIEWS * view {
                return Err(PredictError::Input { index, found: v.rgb.len(), expected: VIEWS * view, side: s });
            }
        }
        let keys: Vec<u64> = batch.iter().map(|v| xxh64(v.rgb, 0)).collect();
        let found: Vec<Option<Arc<Prediction>>> = match self.memo.lock() {
            Ok(mut m) => keys.iter().map(|&k| m.get(k)).collect(),
            Err(_) => vec![None; batch.len()],
        };
        let missed: Vec<&[u8]> = found.iter().zip(batch).filter(|(p, _)| p.is_none()).map(|(_, v)| v.rgb).collect();
        let mut fresh = if missed.is_empty() { Vec::new() } else { self.run_networks(&missed, hw)? }.into_iter();
        let mut memo = self.memo.lock().ok();
        let mut out = Vec::with_capacity(batch.len());
        for ((p, v), &key) in found.into_iter().zip(batch).zip(&keys) {
            let p = match p {
                Some(p) => p,
                None => {
                    let p = Arc::new(fresh.next().ok_or_else(|| {
                        candle_core::Error::Msg("the networks returned fewer predictions than views".into())
                    })?);
                    if let Some(m) = memo.as_mut() {
                        m.insert(key, p.clone());
                    }
                    p
                }
            };
            let map = p.free.iter().map(|&f| f32::from(f)).collect();
            let mask = p.classes.iter().map(|&c| f32::from(c == v.target)).collect();
            out.push(vec![map, mask]);
        }
        Ok(out)
    }

    /// Both networks on sets of cross-views (checked to be `VIEWS` views of `hw` pixels each).
    fn run_networks(&self, rgbs: &[&[u8]], hw: usize) -> Result<Vec<Prediction>, PredictError> {
        let (s, n) = (self.side, rgbs.len());
        let mut views = Vec::with_capacity(n * VIEWS * 3 * hw);
        for rgb in rgbs {
            for one in rgb.chunks_exact(3 * hw) {
                push_planes(&mut views, one, hw);
            }
        }
        let views = Tensor::from_vec(views, (n, VIEWS, 3, s, s), &self.device)?;
        let front = views.narrow(1, 0, 1)?.squeeze(1)?.contiguous()?;
        let cells = self.mapper.net.forward_t(&views, false)?.argmax(1)?.to_vec3::<u32>()?;
        let classes = self.segmenter.net.forward_t(&front, false)?.argmax(1)?.to_vec3::<u32>()?;
        Ok(cells
            .iter()
            .zip(&classes)
            .map(|(cells, classes)| {
                let mut free = Vec::with_capacity(self.map_size * self.map_size);
                for &i in &self.resample {
                    let row = &cells[i];
                    free.extend(self.resample.iter().map(|&j| u8::from(row[j] == FREE)));
                }
                // class ids fit a byte: the segmenter was checked to have the simulator's classes
                let classes = classes.iter().flatten().map(|&c| c.min(255) as u8).collect();
                Prediction { free, classes }
            })
            .collect())
    }

    /// The predicted planes of in-process environments' current states (their cameras must render
    /// the policy's image size).
    pub fn predict_envs<'a>(
        &self,
        envs: impl IntoIterator<Item = &'a Env>,
    ) -> Result<Vec<Vec<Vec<f32>>>, PredictError> {
        let s = self.side;
        let mut rgb = Vec::new();
        let mut targets = Vec::new();
        let mut frames: [Frame; VIEWS] = std::array::from_fn(|_| Frame::new(s, s));
        for env in envs {
            let cam = env.camera();
            if cam.width != s || cam.height != s {
                return Err(PredictError::Input {
                    index: targets.len(),
                    found: VIEWS * cam.width * cam.height * 3,
                    expected: VIEWS * s * s * 3,
                    side: s,
                });
            }
            env.render_views(&mut frames);
            for f in &frames {
                rgb.extend_from_slice(&f.rgb);
            }
            targets.push(env.target().class_id());
        }
        let per = VIEWS * 3 * s * s;
        let batch: Vec<ViewsRef<'_>> =
            rgb.chunks_exact(per).zip(&targets).map(|(rgb, &target)| ViewsRef { rgb, target }).collect();
        self.predict(&batch)
    }
}

fn load_net<N: Network>(net: &'static str, path: &Path, device: &Device) -> Result<Model<N>, PredictError> {
    Model::<N>::from_checkpoint(path, device).map(|(m, _)| m).map_err(|source| PredictError::Load {
        net,
        path: path.to_path_buf(),
        cause: Box::new(source),
    })
}

/// Interleaved RGB bytes of one view to 3 channel planes in [0, 1], as the pre-training batches.
fn push_planes(out: &mut Vec<f32>, rgb: &[u8], hw: usize) {
    for c in 0..3 {
        out.extend(rgb.chunks_exact(3).take(hw).map(|px| f32::from(px[c]) / 255.0));
    }
}

/// For each of `cells` rows of a centred map `extent` metres wide, the row of a centred map of
/// `src_cells` rows over `src_extent` metres whose cell holds its centre (nearest neighbour).
fn resample_table(cells: usize, extent: f64, src_cells: usize, src_extent: f64) -> Vec<usize> {
    let (n, m) = (cells as f64, src_cells as f64);
    let scale = (m * extent) / (n * src_extent);
    (0..cells)
        .map(|i| {
            let f = m / 2.0 + (i as f64 + 0.5 - n / 2.0) * scale;
            (f.floor().max(0.0) as usize).min(src_cells.saturating_sub(1))
        })
        .collect()
}

/// Tiny randomly initialised checkpoints for tests (a mapper of 4 x 32 x 32 views to an 8 x 8 map
/// over 3.2 m, a segmenter of the simulator's classes), written to `dir`.
#[cfg(test)]
pub(crate) fn tiny_checkpoints(dir: &Path) -> PredictorPaths {
    use cogmap_models::nets::{MapperConfig, SegmenterConfig};
    let paths = PredictorPaths { mapper: dir.join("mapper.safetensors"), segmenter: dir.join("segmenter.safetensors") };
    let mapper = MapperConfig { image_size: 32, encoder_channels: vec![8, 8, 8], ..MapperConfig::tiny() };
    Model::<Mapper>::new(&mapper, 1, &Device::Cpu).and_then(|m| m.save(&paths.mapper)).ok();
    let segmenter = SegmenterConfig::tiny(num_classes());
    Model::<Segmenter>::new(&segmenter, 2, &Device::Cpu).and_then(|m| m.save(&paths.segmenter)).ok();
    paths
}

#[cfg(test)]
mod tests {
    use super::*;
    use cogmap_models::nets::{MapperConfig, SegmenterConfig};

    #[test]
    fn resampling_is_the_identity_or_nearest_or_a_centred_crop() {
        assert_eq!(resample_table(8, 3.2, 8, 3.2), (0..8).collect::<Vec<_>>());
        assert_eq!(resample_table(4, 3.2, 8, 3.2), vec![1, 3, 5, 7]);
        assert_eq!(resample_table(8, 3.2, 4, 3.2), vec![0, 0, 1, 1, 2, 2, 3, 3]);
        // half the extent: the middle half of the source
        assert_eq!(resample_table(4, 1.6, 8, 3.2), vec![2, 3, 4, 5]);
    }

    #[test]
    fn planes_are_binary_and_shaped_for_the_policy() {
        let policy = PolicyConfig { image_size: 32, ..PolicyConfig::tiny(PolicyVariant::Ours) };
        let mapper = MapperConfig { image_size: 32, encoder_channels: vec![8, 8, 8], ..MapperConfig::tiny() };
        let paths = PredictorPaths { mapper: "m".into(), segmenter: "s".into() };
        let p = Predictor::new(
            Model::new(&mapper, 1, &Device::Cpu).unwrap(),
            Model::new(&SegmenterConfig::tiny(num_classes()), 2, &Device::Cpu).unwrap(),
            paths,
            &policy,
            &PlaneSpec::default(),
        )
        .unwrap();
        let rgb: Vec<u8> = (0..VIEWS * 3 * 32 * 32).map(|i| (i * 7 % 251) as u8).collect();
        let planes = p.predict(&[ViewsRef { rgb: &rgb, target: 5 }, ViewsRef { rgb: &rgb, target: 6 }]).unwrap();
        assert_eq!(planes.len(), 2);
        for e in &planes {
            assert_eq!((e.len(), e[0].len(), e[1].len()), (2, 64, 1024));
            assert!(e.iter().flatten().all(|&v| v == 0.0 || v == 1.0));
        }
        assert_eq!(planes[0][0], planes[1][0], "the same views give the same map");
        // The mask is the segmenter's arg-max class of the front view compared with the target,
        // and the map the mapper's arg-max compared with the free class.
        let mut x = Vec::new();
        for view in rgb.chunks_exact(3 * 32 * 32) {
            push_planes(&mut x, view, 32 * 32);
        }
        let views = Tensor::from_vec(x, (1, VIEWS, 3, 32, 32), &Device::Cpu).unwrap();
        let front = views.narrow(1, 0, 1).unwrap().squeeze(1).unwrap().contiguous().unwrap();
        let classes = p.segmenter.net.forward_t(&front, false).unwrap().argmax(1).unwrap();
        let classes = classes.flatten_all().unwrap().to_vec1::<u32>().unwrap();
        let seen = classes[0] as u8;
        let mask = &p.predict(&[ViewsRef { rgb: &rgb, target: seen }]).unwrap()[0][1];
        assert!(mask.iter().zip(&classes).all(|(&m, &c)| m == f32::from(c == u32::from(seen))));
        assert!(mask[0] == 1.0);
        let cells = p.mapper.net.forward_t(&views, false).unwrap().argmax(1).unwrap();
        let cells = cells.flatten_all().unwrap().to_vec1::<u32>().unwrap();
        assert!(planes[0][0].iter().zip(&cells).all(|(&m, &c)| m == f32::from(c == FREE)));
        let short = p.predict(&[ViewsRef { rgb: &rgb[1..], target: 5 }]).unwrap_err();
        assert!(matches!(short, PredictError::Input { index: 0, .. }), "{short}");
    }

    fn tiny_predictor(memo: usize) -> Predictor {
        let policy = PolicyConfig { image_size: 32, ..PolicyConfig::tiny(PolicyVariant::Ours) };
        let mapper = MapperConfig { image_size: 32, encoder_channels: vec![8, 8, 8], ..MapperConfig::tiny() };
        Predictor::new(
            Model::new(&mapper, 1, &Device::Cpu).unwrap(),
            Model::new(&SegmenterConfig::tiny(num_classes()), 2, &Device::Cpu).unwrap(),
            PredictorPaths { mapper: "m".into(), segmenter: "s".into() },
            &policy,
            &PlaneSpec::default(),
        )
        .unwrap()
        .with_memo(memo)
    }

    #[test]
    fn remembered_predictions_equal_fresh_ones_and_the_memo_is_bounded() {
        let views: Vec<Vec<u8>> =
            (0..3).map(|k| (0..VIEWS * 3 * 32 * 32).map(|i| ((i * 7 + k * 13) % 251) as u8).collect()).collect();
        let batch = |idx: &[usize], target: u8| -> Vec<ViewsRef<'_>> {
            idx.iter().map(|&i| ViewsRef { rgb: &views[i], target }).collect()
        };
        let fresh = tiny_predictor(0);
        let p = tiny_predictor(2);
        let first = p.predict(&batch(&[0, 1], 5)).unwrap();
        assert_eq!(p.memo_stats(), MemoStats { hits: 0, misses: 2, entries: 2 });
        // remembered views give what the networks give, for any target; new views are computed
        let again = p.predict(&batch(&[1, 0, 2], 7)).unwrap();
        assert_eq!(again, fresh.predict(&batch(&[1, 0, 2], 7)).unwrap());
        assert_eq!((again[0][0].clone(), again[1][0].clone()), (first[1][0].clone(), first[0][0].clone()));
        assert_eq!(p.memo_stats(), MemoStats { hits: 2, misses: 3, entries: 2 });
        // bounded: the third views pushed out the oldest (views 0), which is computed again
        assert_eq!(p.predict(&batch(&[0], 5)).unwrap(), first[..1]);
        assert_eq!(p.memo_stats(), MemoStats { hits: 2, misses: 4, entries: 2 });
        assert_eq!(fresh.memo_stats().entries, 0, "a memo of 0 remembers nothing");
    }
}

#[cfg(test)]
mod load_tests {
    use super::*;
    use cogmap_models::nets::{MapperConfig, SegmenterConfig};
    use cogmap_sim::episode::{EpisodeConfig, World};
    use cogmap_sim::procgen::{Split, generate_split};
    use cogmap_sim::render::Camera;
    use std::sync::Arc;

    fn policy() -> PolicyConfig {
        PolicyConfig { image_size: 32, ..PolicyConfig::tiny(PolicyVariant::Ours) }
    }

    fn save_mapper(dir: &Path, name: &str, cfg: &MapperConfig) -> PathBuf {
        let path = dir.join(name);
        Model::<Mapper>::new(cfg, 3, &Device::Cpu).unwrap().save(&path).unwrap();
        path
    }

    #[test]
    fn checkpoints_load_and_predict_in_process_environments() {
        let dir = tempfile::tempdir().unwrap();
        let paths = tiny_checkpoints(dir.path());
        let p = Predictor::load(&paths, &policy(), &PlaneSpec::default()).unwrap();
        let world = Arc::new(World::new(generate_split(Split::Val, 0).unwrap()).unwrap());
        let camera = Camera { width: 32, height: 32, ..Camera::default() };
        let envs: Vec<Env> =
            (0..3).map(|s| Env::new(world.clone(), camera, EpisodeConfig::default(), s).unwrap()).collect();
        let planes = p.predict_envs(&envs).unwrap();
        assert_eq!(planes.len(), 3);
        for e in &planes {
            assert_eq!((e.len(), e[0].len(), e[1].len()), (2, 64, 1024));
            assert!(e.iter().flatten().all(|&v| v == 0.0 || v == 1.0));
        }
        // The same files give the same planes; one environment alone gives its batch row.
        let again = Predictor::load(&paths, &policy(), &PlaneSpec::default()).unwrap();
        assert_eq!(again.predict_envs(&envs).unwrap(), planes);
        assert_eq!(p.predict_envs(&envs[1..2]).unwrap()[0], planes[1]);
        // A camera of another size is refused.
        let small = Env::new(world, Camera { width: 16, height: 16, ..Camera::default() }, EpisodeConfig::default(), 0)
            .unwrap();
        assert!(matches!(p.predict_envs([&small]), Err(PredictError::Input { .. })));
    }

    #[test]
    fn missing_and_mismatched_checkpoints_are_refused_clearly() {
        let dir = tempfile::tempdir().unwrap();
        let good = tiny_checkpoints(dir.path());
        let obs = PlaneSpec::default();
        let msg = |paths: &PredictorPaths, policy: &PolicyConfig, obs: &PlaneSpec| {
            Predictor::load(paths, policy, obs).unwrap_err().to_string()
        };
        let missing = PredictorPaths { mapper: dir.path().join("nope.safetensors"), ..good.clone() };
        let e = msg(&missing, &policy(), &obs);
        assert!(e.contains("mapper") && e.contains("nope.safetensors"), "{e}");
        let missing = PredictorPaths { segmenter: dir.path().join("gone.safetensors"), ..good.clone() };
        let e = msg(&missing, &policy(), &obs);
        assert!(e.contains("segmenter") && e.contains("gone.safetensors"), "{e}");
        // The files swapped: each holds the other kind of network.
        let swapped = PredictorPaths { mapper: good.segmenter.clone(), segmenter: good.mapper.clone() };
        let e = msg(&swapped, &policy(), &obs);
        assert!(e.contains("holds a `segmenter` network, not a `mapper`"), "{e}");
        // A mapper of 16 px views for a policy of 32 px images.
        let m16 = save_mapper(dir.path(), "m16.safetensors", &MapperConfig::tiny());
        let e = msg(&PredictorPaths { mapper: m16.clone(), ..good.clone() }, &policy(), &obs);
        assert!(e.contains("16 x 16 views") && e.contains("32 x 32") && e.contains("m16.safetensors"), "{e}");
        // The policy's map covers more than the mapper's; less is a centred crop.
        let e = msg(&good, &policy(), &PlaneSpec { map_extent: 4.0, ..obs });
        assert!(e.contains("covers 4 m") && e.contains("only 3.2 m"), "{e}");
        assert!(Predictor::load(&good, &policy(), &PlaneSpec { map_extent: 1.6, ..obs }).is_ok());
        // Another map size is resampled.
        let big = PolicyConfig { map_size: 16, ..policy() };
        let p = Predictor::load(&good, &big, &obs).unwrap();
        let rgb = vec![128u8; VIEWS * 3 * 32 * 32];
        assert_eq!(p.predict(&[ViewsRef { rgb: &rgb, target: 3 }]).unwrap()[0][0].len(), 256);
        // A segmenter of other classes; a policy that does not take a map and a mask.
        let s5 = dir.path().join("s5.safetensors");
        Model::<Segmenter>::new(&SegmenterConfig::tiny(5), 1, &Device::Cpu).unwrap().save(&s5).unwrap();
        let e = msg(&PredictorPaths { segmenter: s5, ..good.clone() }, &policy(), &obs);
        assert!(e.contains("predicts 5 classes") && e.contains("s5.safetensors"), "{e}");
        let aop = PolicyConfig { image_size: 32, ..PolicyConfig::tiny(PolicyVariant::Aop) };
        assert!(matches!(Predictor::load(&good, &aop, &obs), Err(PredictError::Variant(PolicyVariant::Aop))));
        // Images too small for the segmenter's dilations (16 px: a 2 x 2 map at stride 8).
        let p16 = PolicyConfig::tiny(PolicyVariant::Ours);
        let e = msg(&PredictorPaths { mapper: m16, ..good }, &p16, &obs);
        assert!(e.contains("segmenter") && e.contains("cannot take 16 x 16"), "{e}");
    }
}
