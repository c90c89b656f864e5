//! One shard file: the samples of a group of houses as u8 safetensors named after the struct
//! fields, with a small JSON header (`__metadata__["cogmap_dataset"]`) naming the kind and version.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::TensorView;
use safetensors::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};

use crate::error::DatasetError;
use crate::kind::Kind;
use crate::manifest::FORMAT_VERSION;
use crate::samples::{MapperSamples, NUM_ACTIONS, PlannerSamples, SCALES, Samples, SegmenterSamples, VIEWS};

/// The metadata key of a shard's header.
const META_KEY: &str = "cogmap_dataset";

/// What a shard says about itself.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
struct ShardMeta {
    format_version: u32,
    kind: Kind,
    samples: usize,
    first_house: u64,
    houses: usize,
}

/// The bytes of a shard holding `samples` of houses `first_house .. first_house + houses`.
pub(crate) fn encode(samples: &Samples, first_house: u64, houses: usize) -> Result<Vec<u8>, DatasetError> {
    samples.validate()?;
    let n = samples.len();
    let tensors: Vec<(&str, Vec<usize>, &[u8])> = match samples {
        Samples::Mapper(s) => vec![
            ("views", vec![n, VIEWS, 3, s.image_size, s.image_size], &s.views),
            ("maps", vec![n, s.map_cells, s.map_cells], &s.maps),
        ],
        Samples::Segmenter(s) => vec![
            ("images", vec![n, 3, s.image_size, s.image_size], &s.images),
            ("labels", vec![n, s.image_size, s.image_size], &s.labels),
        ],
        Samples::Planner(s) => vec![
            ("maps", vec![n, SCALES, s.classes, s.cells, s.cells], &s.maps),
            ("targets", vec![n], &s.targets),
            ("actions", vec![n], &s.actions),
            ("optimal", vec![n, NUM_ACTIONS], &s.optimal),
        ],
    };
    let internal = |e: safetensors::SafeTensorError| DatasetError::Internal(format!("safetensors: {e}"));
    let views = tensors
        .into_iter()
        .map(|(name, shape, data)| TensorView::new(Dtype::U8, shape, data).map(|v| (name, v)))
        .collect::<Result<Vec<_>, _>>()
        .map_err(internal)?;
    let meta = ShardMeta { format_version: FORMAT_VERSION, kind: samples.kind(), samples: n, first_house, houses };
    let meta_json = serde_json::to_string(&meta).map_err(|e| DatasetError::Internal(e.to_string()))?;
    // a single metadata entry keeps the header bytes deterministic (safetensors keeps it in a HashMap)
    let info = HashMap::from([(META_KEY.to_string(), meta_json)]);
    safetensors::serialize(views, Some(info)).map_err(internal)
}

/// Decodes and checks a shard's bytes: the header, the kind, the tensors' names, types and shapes,
/// and the label ranges. `path` names the file in errors.
pub(crate) fn decode(bytes: &[u8], path: &Path, kind: Kind) -> Result<Samples, DatasetError> {
    let corrupt = |reason: String| DatasetError::CorruptShard { path: path.to_path_buf(), reason };
    let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(format!("not a safetensors file: {e}")))?;
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(format!("bad header: {e}")))?;
    let meta_json = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(META_KEY))
        .ok_or_else(|| corrupt(format!("no {META_KEY} metadata (not a cogmap dataset shard)")))?;
    let meta: ShardMeta =
        serde_json::from_str(meta_json).map_err(|e| corrupt(format!("bad {META_KEY} metadata: {e}")))?;
    if meta.format_version != FORMAT_VERSION {
        return Err(corrupt(format!("format version {}, expected {FORMAT_VERSION}", meta.format_version)));
    }
    if meta.kind != kind {
        return Err(corrupt(format!("holds {} samples, the dataset is {kind}", meta.kind)));
    }
    let n = meta.samples;
    let get = |name: &str, rank: usize| -> Result<(Vec<usize>, Vec<u8>), DatasetError> {
        let t = st.tensor(name).map_err(|e| corrupt(format!("tensor {name}: {e}")))?;
        if t.dtype() != Dtype::U8 || t.shape().len() != rank || t.shape()[0] != n {
            return Err(corrupt(format!(
                "tensor {name} is {:?} {:?}, expected u8 of rank {rank} with {n} samples",
                t.dtype(),
                t.shape()
            )));
        }
        Ok((t.shape().to_vec(), t.data().to_vec()))
    };
    let square = |name: &str, shape: &[usize], at: usize| -> Result<usize, DatasetError> {
        if shape[at] == shape[at + 1] {
            Ok(shape[at])
        } else {
            Err(corrupt(format!("tensor {name} {shape:?} is not square")))
        }
    };
    let samples = match kind {
        Kind::Mapper => {
            let (vs, views) = get("views", 5)?;
            let (ms, maps) = get("maps", 3)?;
            if vs[1] != VIEWS || vs[2] != 3 {
                return Err(corrupt(format!("views {vs:?} must be (n, 4, 3, H, W)")));
            }
            Samples::Mapper(MapperSamples {
                n,
                image_size: square("views", &vs, 3)?,
                map_cells: square("maps", &ms, 1)?,
                views,
                maps,
            })
        }
        Kind::Segmenter => {
            let (is, images) = get("images", 4)?;
            let (ls, labels) = get("labels", 3)?;
            let image_size = square("images", &is, 2)?;
            if is[1] != 3 || ls[1..] != [image_size, image_size] {
                return Err(corrupt(format!("images {is:?} and labels {ls:?} must be (n, 3, H, W) and (n, H, W)")));
            }
            Samples::Segmenter(SegmenterSamples { n, image_size, images, labels })
        }
        Kind::Planner => {
            let (ms, maps) = get("maps", 5)?;
            let (_, targets) = get("targets", 1)?;
            let (_, actions) = get("actions", 1)?;
            let (os, optimal) = get("optimal", 2)?;
            if ms[1] != SCALES || os[1] != NUM_ACTIONS {
                return Err(corrupt(format!("maps {ms:?} and optimal {os:?} must be (n, 3, C, S, S) and (n, 6)")));
            }
            Samples::Planner(PlannerSamples {
                n,
                classes: ms[2],
                cells: square("maps", &ms, 3)?,
                maps,
                targets,
                actions,
                optimal,
            })
        }
    };
    samples.validate().map_err(|e| corrupt(e.to_string()))?;
    Ok(samples)
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    fn planner() -> Samples {
        Samples::Planner(PlannerSamples {
            n: 2,
            classes: 3,
            cells: 2,
            maps: (0..2 * 3 * 3 * 4).map(|i| (i % 2) as u8).collect(),
            targets: vec![1, 2],
            actions: vec![4, 0],
            optimal: vec![0, 0, 0, 0, 1, 1, 1, 0, 0, 0, 0, 0],
        })
    }

    #[test]
    fn round_trip_and_stable_bytes() {
        let p = Path::new("x.safetensors");
        let s = planner();
        let a = encode(&s, 3, 1).unwrap();
        assert_eq!(a, encode(&s, 3, 1).unwrap());
        assert_eq!(decode(&a, p, Kind::Planner).unwrap(), s);
        let err = decode(&a, p, Kind::Mapper).unwrap_err();
        assert!(err.to_string().contains("holds planner samples"), "{err}");
        let empty = Samples::Mapper(MapperSamples { n: 0, image_size: 4, map_cells: 2, ..Default::default() });
        assert_eq!(decode(&encode(&empty, 0, 1).unwrap(), p, Kind::Mapper).unwrap(), empty);
    }

    #[test]
    fn bad_labels_and_garbage_are_refused() {
        let p = Path::new("x.safetensors");
        let Samples::Planner(mut s) = planner() else { unreachable!() };
        s.actions[1] = 3; // not among the optimal actions of sample 1
        assert!(encode(&Samples::Planner(s), 0, 1).is_err());
        assert!(matches!(decode(b"garbage", p, Kind::Planner), Err(DatasetError::CorruptShard { .. })));
        let plain =
            safetensors::serialize([("maps", TensorView::new(Dtype::U8, vec![1], &[0]).unwrap())], None).unwrap();
        let err = decode(&plain, p, Kind::Planner).unwrap_err();
        assert!(err.to_string().contains("not a cogmap dataset shard"), "{err}");
    }
}
