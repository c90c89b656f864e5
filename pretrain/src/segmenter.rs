//! The segmenter's task: an RGB view to per-pixel classes, softmax cross-entropy (eq. 3.2),
//! validated by mean IoU over the classes present in the ground truth or the prediction.

use candle_core::{D, Device, Tensor};
use cogmap_dataset::SegmenterSamples;
use cogmap_models::loss::{Confusion, pixel_cross_entropy};
use cogmap_models::nets::{Segmenter, SegmenterConfig};

use crate::batch::segmenter_batch;
use crate::error::{PretrainError, Result};
use crate::trainer::{Metrics, Task};

const EVAL_BATCH: usize = 64;

/// Checks that samples fit a segmenter configuration.
pub fn check_fit(s: &SegmenterSamples, cfg: &SegmenterConfig, what: &str) -> Result<()> {
    if s.n == 0 {
        return Err(PretrainError::Mismatch(format!("{what} has no samples")));
    }
    if let Some(bad) = s.labels.iter().find(|&&l| usize::from(l) >= cfg.num_classes) {
        return Err(PretrainError::Mismatch(format!(
            "{what}: label {bad} is out of range for the segmenter's {} classes",
            cfg.num_classes
        )));
    }
    if !s.image_size.is_multiple_of(8) {
        return Err(PretrainError::Mismatch(format!(
            "{what}: {} px images (the segmenter needs a multiple of 8)",
            s.image_size
        )));
    }
    Ok(())
}

/// Confusion matrix of a segmenter over all samples (inference mode).
pub fn confusion(net: &Segmenter, s: &SegmenterSamples, classes: usize, device: &Device) -> Result<Confusion> {
    let mut c = Confusion::new(classes);
    let all: Vec<usize> = (0..s.n).collect();
    for chunk in all.chunks(EVAL_BATCH) {
        let (x, y) = segmenter_batch(s, chunk, &vec![false; chunk.len()], device)?;
        c.add_logits(&net.forward_t(&x, false)?, &y, None)?;
    }
    Ok(c)
}

/// Class weights `(median frequency / frequency) ^ power` from the pixel counts of `labels`
/// (classes that never occur get the largest weight seen), clipped to [0.05, 20].
pub fn class_weights(labels: &[u8], classes: usize, power: f64) -> Vec<f32> {
    let mut counts = vec![0u64; classes];
    for &l in labels {
        if let Some(c) = counts.get_mut(usize::from(l)) {
            *c += 1;
        }
    }
    let total = counts.iter().sum::<u64>().max(1) as f64;
    let mut present: Vec<f64> = counts.iter().filter(|&&c| c > 0).map(|&c| c as f64 / total).collect();
    present.sort_by(f64::total_cmp);
    let median = present.get(present.len() / 2).copied().unwrap_or(1.0);
    let w: Vec<f64> = counts
        .iter()
        .map(|&c| if c == 0 { 0.0 } else { (median / (c as f64 / total)).powf(power).clamp(0.05, 20.0) })
        .collect();
    let top = w.iter().copied().fold(0.0, f64::max).max(1.0);
    w.iter().map(|&v| if v == 0.0 { top as f32 } else { v as f32 }).collect()
}

/// Per-pixel softmax cross-entropy weighted by the class of each pixel's label (weighted mean).
pub fn weighted_pixel_cross_entropy(logits: &Tensor, labels: &Tensor, weights: &Tensor) -> Result<Tensor> {
    let (n, k, h, w) = logits.dims4()?;
    let flat = logits.permute((0, 2, 3, 1))?.reshape((n * h * w, k))?;
    let labels = labels.flatten_all()?;
    let logp = candle_nn::ops::log_softmax(&flat, D::Minus1)?;
    let nll = logp.gather(&labels.unsqueeze(1)?, 1)?.squeeze(1)?.neg()?;
    let pw = weights.index_select(&labels, 0)?;
    Ok(((nll * &pw)?.sum_all()? / pw.sum_all()?)?)
}

/// Training and validation samples of the segmenter.
pub struct SegmenterTask {
    /// Training samples.
    pub train: SegmenterSamples,
    /// Held-out samples (validation houses).
    pub val: SegmenterSamples,
    /// Classes of the network.
    pub classes: usize,
    /// Per-class loss weights (`None`: the plain cross-entropy).
    pub weights: Option<Tensor>,
    /// Where tensors live.
    pub device: Device,
}

impl Task for SegmenterTask {
    type Net = Segmenter;

    fn len(&self) -> usize {
        self.train.n
    }

    fn loss(&self, net: &Segmenter, idx: &[usize], mirror: &[bool]) -> Result<Tensor> {
        let (x, y) = segmenter_batch(&self.train, idx, mirror, &self.device)?;
        let logits = net.forward_t(&x, true)?;
        match &self.weights {
            None => Ok(pixel_cross_entropy(&logits, &y, None)?),
            Some(w) => weighted_pixel_cross_entropy(&logits, &y, w),
        }
    }

    fn validate(&self, net: &Segmenter) -> Result<Metrics> {
        let c = confusion(net, &self.val, self.classes, &self.device)?;
        let present = c.iou().iter().filter(|v| v.is_some()).count();
        Ok(Metrics::from([
            ("mean_iou".to_string(), c.mean_iou()),
            ("pixel_accuracy".to_string(), c.pixel_accuracy()),
            ("classes_counted".to_string(), present as f64),
        ]))
    }

    fn primary_metric(&self) -> &'static str {
        "mean_iou"
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rare_classes_weigh_more_and_weighting_matches_the_plain_loss_when_uniform() {
        let labels: Vec<u8> = [vec![0u8; 80], vec![1u8; 15], vec![2u8; 5]].concat();
        let w = class_weights(&labels, 4, 0.5);
        assert!(w[0] < w[1] && w[1] < w[2], "{w:?}");
        assert_eq!(w[3], w[2], "an absent class gets the largest weight");
        assert!((class_weights(&labels, 4, 0.0)[0] - 1.0).abs() < 1e-6);
        let dev = Device::Cpu;
        let logits = Tensor::from_vec(
            (0..2 * 3 * 2 * 2).map(|i| (i as f32 * 0.37).sin()).collect::<Vec<_>>(),
            (2, 3, 2, 2),
            &dev,
        )
        .unwrap();
        let y = Tensor::from_vec(vec![0u32, 1, 2, 1, 0, 0, 2, 1], (2, 2, 2), &dev).unwrap();
        let plain = pixel_cross_entropy(&logits, &y, None).unwrap().to_scalar::<f32>().unwrap();
        let ones = Tensor::ones(3, candle_core::DType::F32, &dev).unwrap();
        let same = weighted_pixel_cross_entropy(&logits, &y, &ones).unwrap().to_scalar::<f32>().unwrap();
        assert!((plain - same).abs() < 1e-5, "{plain} vs {same}");
        let skew = Tensor::new(&[1f32, 1.0, 5.0], &dev).unwrap();
        let weighted = weighted_pixel_cross_entropy(&logits, &y, &skew).unwrap().to_scalar::<f32>().unwrap();
        assert!((weighted - plain).abs() > 1e-4);
    }
}
