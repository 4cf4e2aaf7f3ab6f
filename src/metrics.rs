//! The paper's metrics, as upstream computes them: IoU per class (`IntersectionOverUnion`) and
//! the temporally consistent panoptic metric (`PanopticMetric`: VPQ = `pq[vehicle]`).

use std::collections::{BTreeMap, HashMap};

/// Accumulates per-class IoU over many samples. Its sums are pixel counts (exact in f64), so
/// accumulators of disjoint sample sets merge exactly in any order ([`IouMetric::absorb`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct IouMetric {
    n_classes: usize,
    tp: Vec<f64>,
    fp: Vec<f64>,
    #[serde(rename = "fn")]
    fn_: Vec<f64>,
    support: Vec<f64>,
}

impl IouMetric {
    /// An empty accumulator over `n_classes` classes.
    pub fn new(n_classes: usize) -> Self {
        IouMetric {
            n_classes,
            tp: vec![0.0; n_classes],
            fp: vec![0.0; n_classes],
            fn_: vec![0.0; n_classes],
            support: vec![0.0; n_classes],
        }
    }

    /// Class maps of equal length (values >= n_classes count for no class).
    pub fn update(&mut self, pred: &[i64], target: &[i64]) {
        for (&p, &t) in pred.iter().zip(target) {
            for c in 0..self.n_classes as i64 {
                let (pc, tc) = (p == c, t == c);
                let ci = c as usize;
                if pc && tc {
                    self.tp[ci] += 1.0;
                } else if pc {
                    self.fp[ci] += 1.0;
                } else if tc {
                    self.fn_[ci] += 1.0;
                }
                if tc {
                    self.support[ci] += 1.0;
                }
            }
        }
    }

    /// Adds another accumulator's counts (same class count).
    pub fn absorb(&mut self, o: &IouMetric) {
        for c in 0..self.n_classes.min(o.n_classes) {
            self.tp[c] += o.tp[c];
            self.fp[c] += o.fp[c];
            self.fn_[c] += o.fn_[c];
            self.support[c] += o.support[c];
        }
    }

    /// Classes it scores.
    pub fn n_classes(&self) -> usize {
        self.n_classes
    }

    /// Per class IoU, tp / (tp + fp + fn), as upstream's `IntersectionOverUnion.compute`.
    pub fn compute(&self) -> Vec<f64> {
        (0..self.n_classes)
            .map(|c| {
                if self.support[c] + self.tp[c] + self.fp[c] == 0.0 {
                    0.0
                } else {
                    (self.tp[c] as f32 / (self.tp[c] + self.fp[c] + self.fn_[c]) as f32) as f64
                }
            })
            .collect()
    }
}

/// Panoptic quality, temporally consistent: an id switch counts as a false positive and a
/// false negative. Accumulates over sequences.
///
/// The sums are f32, as upstream's. tp/fp/fn are counts (exact below 2^24), but the IoU sum
/// depends on the order of its additions, so every addend is also kept in `terms`:
/// [`PanopticMetric::absorb`] replays them, which makes folding per-window accumulators in
/// dataset order bit-identical to one pass over the dataset (what sharded evaluation needs).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PanopticMetric {
    n_classes: usize,
    vehicle_id: usize,
    iou: Vec<f32>,
    tp: Vec<f32>,
    fp: Vec<f32>,
    #[serde(rename = "fn")]
    fn_: Vec<f32>,
    /// (class, IoU) in the order they were added to `iou`.
    terms: Vec<(usize, f32)>,
}

/// Upstream's panoptic scores, per class (index 1 = vehicle: VPQ is `pq[1]`).
#[derive(Debug, Clone, serde::Serialize)]
pub struct PanopticScores {
    /// Panoptic quality: the matched instances' IoU sum over the denominator (SQ x RQ).
    pub pq: Vec<f64>,
    /// Segmentation quality: the matched instances' IoU sum over their count.
    pub sq: Vec<f64>,
    /// Recognition quality: tp over the denominator.
    pub rq: Vec<f64>,
    /// tp + fp / 2 + fn / 2, the sums' denominator.
    pub denominator: Vec<f64>,
}

impl PanopticMetric {
    /// An empty accumulator over `n_classes` classes (vehicle class 1).
    pub fn new(n_classes: usize) -> Self {
        PanopticMetric {
            n_classes,
            vehicle_id: 1,
            iou: vec![0.0; n_classes],
            tp: vec![0.0; n_classes],
            fp: vec![0.0; n_classes],
            fn_: vec![0.0; n_classes],
            terms: Vec::new(),
        }
    }

    /// Adds another accumulator (of later samples) as if its sequences had been updated here.
    pub fn absorb(&mut self, o: &PanopticMetric) {
        for c in 0..self.n_classes.min(o.n_classes) {
            self.tp[c] += o.tp[c];
            self.fp[c] += o.fp[c];
            self.fn_[c] += o.fn_[c];
        }
        for &(c, v) in &o.terms {
            if c < self.n_classes {
                self.iou[c] += v;
                self.terms.push((c, v));
            }
        }
    }

    /// Classes it scores.
    pub fn n_classes(&self) -> usize {
        self.n_classes
    }

    /// One sequence: pred and gt instance ids, (T, H*W) frames; 0 is background.
    pub fn update_sequence(&mut self, pred: &[Vec<i64>], gt: &[Vec<i64>]) {
        let mut mapping: HashMap<i64, i64> = HashMap::new();
        for (p, g) in pred.iter().zip(gt) {
            self.update_frame(p, g, &mut mapping);
        }
    }

    fn update_frame(
        &mut self,
        pred_inst: &[i64],
        gt_inst: &[i64],
        mapping: &mut HashMap<i64, i64>,
    ) {
        let nc = self.n_classes as i64;
        // Combined ids after dropping void: stuff class c -> c, instance k -> k - 1 + nc.
        let combine = |inst: i64| -> (i64, i64) {
            if inst > 0 {
                (inst - 1 + nc, 1)
            } else {
                (0, 0)
            }
        };
        let mut conf: BTreeMap<(i64, i64), u64> = BTreeMap::new();
        let mut pred_cls: HashMap<i64, i64> = HashMap::new();
        let mut tgt_cls: HashMap<i64, i64> = HashMap::new();
        let mut pred_sum: HashMap<i64, u64> = HashMap::new();
        let mut tgt_sum: HashMap<i64, u64> = HashMap::new();
        for c in 0..nc {
            pred_cls.insert(c, c);
            tgt_cls.insert(c, c);
        }
        for (&p, &g) in pred_inst.iter().zip(gt_inst) {
            let (pi, pc) = combine(p);
            let (ti, tc) = combine(g);
            if p > 0 {
                pred_cls.insert(pi, pc);
            }
            if g > 0 {
                tgt_cls.insert(ti, tc);
            }
            *conf.entry((ti, pi)).or_insert(0) += 1;
            *pred_sum.entry(pi).or_insert(0) += 1;
            *tgt_sum.entry(ti).or_insert(0) += 1;
        }
        let iou_of = |t: i64, p: i64, c: u64| -> f32 {
            let union =
                pred_sum.get(&p).copied().unwrap_or(0) + tgt_sum.get(&t).copied().unwrap_or(0) - c;
            if union > 0 {
                (c as f32 + 1e-9) / (union as f32 + 1e-9)
            } else {
                0.0
            }
        };
        let mut matched_t = std::collections::HashSet::new();
        let mut matched_p = std::collections::HashSet::new();
        for (&(t, p), &c) in conf.iter() {
            let iou = iou_of(t, p, c);
            if iou <= 0.5 {
                continue;
            }
            let (Some(&pc), Some(&tc)) = (pred_cls.get(&p), tgt_cls.get(&t)) else {
                continue;
            };
            if pc != tc {
                continue;
            }
            if t >= nc && p >= nc {
                matched_t.insert(t);
                matched_p.insert(p);
            }
            if pc == self.vehicle_id as i64 {
                if let Some(&prev) = mapping.get(&t) {
                    if prev != p {
                        self.fn_[tc as usize] += 1.0;
                        self.fp[pc as usize] += 1.0;
                        mapping.insert(t, p);
                        continue;
                    }
                }
            }
            self.tp[pc as usize] += 1.0;
            self.iou[pc as usize] += iou;
            self.terms.push((pc as usize, iou));
            mapping.insert(t, p);
        }
        for (&t, &cls) in tgt_cls.iter() {
            if t >= nc && !matched_t.contains(&t) {
                self.fn_[cls as usize] += 1.0;
            }
        }
        for (&p, &cls) in pred_cls.iter() {
            if p >= nc && !matched_p.contains(&p) && pred_sum.get(&p).copied().unwrap_or(0) > 0 {
                self.fp[cls as usize] += 1.0;
            }
        }
    }

    /// The scores of everything accumulated so far, as upstream's `PanopticMetric.compute`.
    pub fn compute(&self) -> PanopticScores {
        let n = self.n_classes;
        let den: Vec<f32> = (0..n)
            .map(|c| self.tp[c] + self.fp[c] / 2.0 + self.fn_[c] / 2.0)
            .collect();
        PanopticScores {
            pq: (0..n)
                .map(|c| (self.iou[c] / den[c].max(1.0)) as f64)
                .collect(),
            sq: (0..n)
                .map(|c| (self.iou[c] / self.tp[c].max(1.0)) as f64)
                .collect(),
            rq: (0..n)
                .map(|c| (self.tp[c] / den[c].max(1.0)) as f64)
                .collect(),
            denominator: den.iter().map(|&d| d as f64).collect(),
        }
    }
}
