//! The mapper's task: 4 cross-views to the egocentric free-space map, softmax cross-entropy
//! (eq. 3.1), validated by mean IoU and pixel accuracy over (occupied, free) on held-out houses.

use candle_core::{Device, Tensor};
use cogmap_dataset::MapperSamples;
use cogmap_models::loss::{Confusion, pixel_cross_entropy};
use cogmap_models::nets::{Mapper, MapperConfig};

use crate::batch::mapper_batch;
use crate::error::{PretrainError, Result};
use crate::trainer::{Metrics, Task};

/// Validation batch size (inference only).
const EVAL_BATCH: usize = 64;

/// Checks that samples fit a mapper configuration.
pub fn check_fit(s: &MapperSamples, cfg: &MapperConfig, what: &str) -> Result<()> {
    if s.image_size != cfg.image_size || s.map_cells != cfg.map_size || cfg.views != 4 {
        return Err(PretrainError::Mismatch(format!(
            "{what}: {} px views and {} cell maps, the mapper takes {} views of {} px and predicts {} cells",
            s.image_size, s.map_cells, cfg.views, cfg.image_size, cfg.map_size
        )));
    }
    if s.n == 0 {
        return Err(PretrainError::Mismatch(format!("{what} has no samples")));
    }
    Ok(())
}

/// Confusion matrix of a mapper over all samples (inference mode).
pub fn confusion(net: &Mapper, s: &MapperSamples, device: &Device) -> Result<Confusion> {
    let mut c = Confusion::new(2);
    let all: Vec<usize> = (0..s.n).collect();
    for chunk in all.chunks(EVAL_BATCH) {
        let (x, y) = mapper_batch(s, chunk, &vec![false; chunk.len()], device)?;
        c.add_logits(&net.forward_t(&x, false)?, &y, None)?;
    }
    Ok(c)
}

/// Training and validation samples of the mapper.
pub struct MapperTask {
    /// Training samples.
    pub train: MapperSamples,
    /// Held-out samples (validation houses).
    pub val: MapperSamples,
    /// Where tensors live.
    pub device: Device,
}

impl Task for MapperTask {
    type Net = Mapper;

    fn len(&self) -> usize {
        self.train.n
    }

    fn loss(&self, net: &Mapper, idx: &[usize], mirror: &[bool]) -> Result<Tensor> {
        let (x, y) = mapper_batch(&self.train, idx, mirror, &self.device)?;
        Ok(pixel_cross_entropy(&net.forward_t(&x, true)?, &y, None)?)
    }

    fn validate(&self, net: &Mapper) -> Result<Metrics> {
        let c = confusion(net, &self.val, &self.device)?;
        let iou = c.iou();
        Ok(Metrics::from([
            ("mean_iou".to_string(), c.mean_iou()),
            ("pixel_accuracy".to_string(), c.pixel_accuracy()),
            ("iou_occupied".to_string(), iou[0].unwrap_or(0.0)),
            ("iou_free".to_string(), iou[1].unwrap_or(0.0)),
        ]))
    }

    fn primary_metric(&self) -> &'static str {
        "mean_iou"
    }
}
