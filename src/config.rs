//! Typed configuration with the upstream keys (`LIFT.X_BOUND`, `MODEL.ENCODER.NAME`, ...) and
//! defaults. Reads the upstream configuration as JSON; unknown keys are ignored, a value of the
//! wrong type is an error naming the key.

use crate::error::{Error, Result};
use serde_json::{json, Value};

/// The image backbone (`MODEL.ENCODER.NAME`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EncoderName {
    /// `efficientnet-b0`.
    B0,
    /// `efficientnet-b4` (the published model).
    B4,
}

impl EncoderName {
    /// From its upstream name (`efficientnet-b0`, `efficientnet-b4`).
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "efficientnet-b0" => Ok(EncoderName::B0),
            "efficientnet-b4" => Ok(EncoderName::B4),
            other => Err(Error::config(
                "MODEL.ENCODER.NAME",
                format!("unknown encoder {other:?} (expected efficientnet-b0 or efficientnet-b4)"),
            )),
        }
    }
    /// The upstream name.
    pub fn as_str(&self) -> &'static str {
        match self {
            EncoderName::B0 => "efficientnet-b0",
            EncoderName::B4 => "efficientnet-b4",
        }
    }
}

/// `IMAGE.*`: the network's input images and the preprocessing that makes them.
#[derive(Debug, Clone, PartialEq)]
pub struct ImageConfig {
    /// (height, width) of the network input.
    pub final_dim: (usize, usize),
    /// `IMAGE.RESIZE_SCALE`: factor from the original images to the resized ones.
    pub resize_scale: f64,
    /// `IMAGE.TOP_CROP`: rows cut from the top of the resized image.
    pub top_crop: usize,
    /// `IMAGE.ORIGINAL_HEIGHT`: the cameras' image height the config was made for.
    pub original_height: usize,
    /// `IMAGE.ORIGINAL_WIDTH`: the cameras' image width the config was made for.
    pub original_width: usize,
    /// `IMAGE.NAMES`: the cameras, in the network's order.
    pub names: Vec<String>,
}

/// `LIFT.*`: the BEV grid and the depth bins.
#[derive(Debug, Clone, PartialEq)]
pub struct LiftConfig {
    /// [start, end, resolution] in metres: forward, sides, height; depth bins.
    pub x_bound: [f64; 3],
    /// `LIFT.Y_BOUND`: [start, end, resolution] sideways (metres).
    pub y_bound: [f64; 3],
    /// `LIFT.Z_BOUND`: [start, end, resolution] in height (metres).
    pub z_bound: [f64; 3],
    /// `LIFT.D_BOUND`: [start, end, step] of the depth bins (metres).
    pub d_bound: [f64; 3],
}

/// `MODEL.ENCODER.*`: the lift network.
#[derive(Debug, Clone, PartialEq)]
pub struct EncoderConfig {
    /// `MODEL.ENCODER.NAME`.
    pub name: EncoderName,
    /// `MODEL.ENCODER.DOWNSAMPLE`: stride of the encoder's feature map (8 or 16).
    pub downsample: usize,
    /// `MODEL.ENCODER.OUT_CHANNELS`: context channels per frustum point.
    pub out_channels: usize,
    /// `MODEL.ENCODER.USE_DEPTH_DISTRIBUTION`: the head also gives depth logits, softmaxed per
    /// cell (true, the published model); false: context channels only.
    pub use_depth_distribution: bool,
}

/// `MODEL.STCONV.*`: the prediction U-Nets.
#[derive(Debug, Clone, PartialEq)]
pub struct StconvConfig {
    /// `MODEL.STCONV.LATENT_DIM`: channels of the U-Nets' last decoder stage (the heads' input).
    pub latent_dim: usize,
    /// `MODEL.STCONV.NUM_FEATURES`: channels per U-Net scale.
    pub num_features: Vec<usize>,
    /// `MODEL.STCONV.NUM_BLOCKS`: residual blocks per scale.
    pub num_blocks: usize,
    /// `MODEL.STCONV.INPUT_EGOPOSE`: the 6 ego-motion channels appended to the BEV input.
    pub input_egopose: bool,
}

/// The model's configuration, with the upstream keys (`Config::from_json` reads them).
#[derive(Debug, Clone, PartialEq)]
pub struct Config {
    /// `TIME_RECEPTIVE_FIELD`: input frames (3: t-2, t-1, t=0).
    pub time_receptive_field: usize,
    /// `N_FUTURE_FRAMES`: predicted future frames (outputs hold these + 2: t-1 and t=0).
    pub n_future_frames: usize,
    /// `IMAGE.*`.
    pub image: ImageConfig,
    /// `LIFT.*`.
    pub lift: LiftConfig,
    /// `MODEL.ENCODER.*`.
    pub encoder: EncoderConfig,
    /// `MODEL.STCONV.*`.
    pub stconv: StconvConfig,
    /// `SEMANTIC_SEG.WEIGHTS`: its length is the number of segmentation classes.
    pub semantic_seg_weights: Vec<f64>,
}

/// Largest BEV grid / image the engine accepts, to refuse absurd configs before allocating.
const MAX_GRID_CELLS: usize = 4096 * 4096;
const MAX_IMAGE_PIXELS: usize = 8192 * 8192;
const MAX_DEPTH_BINS: usize = 1024;

impl Default for Config {
    fn default() -> Self {
        Config::long()
    }
}

impl Config {
    /// The published long-range configuration: 100 m x 100 m at 0.5 m.
    pub fn long() -> Self {
        Config {
            time_receptive_field: 3,
            n_future_frames: 4,
            image: ImageConfig {
                final_dim: (224, 480),
                resize_scale: 0.3,
                top_crop: 46,
                original_height: 900,
                original_width: 1600,
                names: [
                    "CAM_FRONT_LEFT",
                    "CAM_FRONT",
                    "CAM_FRONT_RIGHT",
                    "CAM_BACK_LEFT",
                    "CAM_BACK",
                    "CAM_BACK_RIGHT",
                ]
                .iter()
                .map(|s| s.to_string())
                .collect(),
            },
            lift: LiftConfig {
                x_bound: [-50.0, 50.0, 0.5],
                y_bound: [-50.0, 50.0, 0.5],
                z_bound: [-10.0, 10.0, 20.0],
                d_bound: [2.0, 50.0, 1.0],
            },
            encoder: EncoderConfig {
                name: EncoderName::B4,
                downsample: 8,
                out_channels: 64,
                use_depth_distribution: true,
            },
            stconv: StconvConfig {
                latent_dim: 16,
                num_features: vec![16, 24, 32, 48, 64],
                num_blocks: 3,
                input_egopose: true,
            },
            semantic_seg_weights: vec![1.0, 2.0],
        }
    }

    /// The published short-range configuration: 30 m x 30 m at 0.15 m.
    pub fn short() -> Self {
        let mut c = Config::long();
        c.lift.x_bound = [-15.0, 15.0, 0.15];
        c.lift.y_bound = [-15.0, 15.0, 0.15];
        c
    }

    /// A published preset: `long` (100 m at 0.5 m) or `short` (30 m at 0.15 m).
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "long" => Ok(Config::long()),
            "short" => Ok(Config::short()),
            other => Err(Error::config(
                "preset",
                format!("unknown preset {other:?} (expected long or short)"),
            )),
        }
    }

    /// Reads an upstream configuration (nested JSON with the upstream key names) over the
    /// defaults.
    pub fn from_json_str(s: &str) -> Result<Self> {
        let v: Value = serde_json::from_str(s)
            .map_err(|e| Error::config("<json>", format!("not valid JSON: {e}")))?;
        Config::from_json(&v)
    }

    /// Reads an upstream configuration already parsed as JSON (see `from_json_str`).
    pub fn from_json(v: &Value) -> Result<Self> {
        if !v.is_object() {
            return Err(Error::config("<root>", "expected a JSON object"));
        }
        let mut c = Config::long();
        let r = Reader(v);
        for (key, slot) in c.slots() {
            slot.read(&r, key)?;
        }
        if let Some(true) = r.bool("MODEL.SUBSAMPLE")? {
            return Err(Error::config(
                "MODEL.SUBSAMPLE",
                "Lyft subsampling is not supported",
            ));
        }
        c.validate()?;
        Ok(c)
    }

    /// Checks every value the engine depends on, and refuses sizes that would need absurd memory.
    pub fn validate(&self) -> Result<()> {
        if self.time_receptive_field == 0 {
            return Err(Error::config("TIME_RECEPTIVE_FIELD", "must be at least 1"));
        }
        if self.n_future_frames == 0 {
            return Err(Error::config(
                "N_FUTURE_FRAMES",
                "0 (the FIERY decoder path) is not supported; PowerBEV predicts future frames",
            ));
        }
        if self.n_future_frames > 64 || self.time_receptive_field > 64 {
            return Err(Error::config("N_FUTURE_FRAMES", "more than 64 frames"));
        }
        for (key, b) in [
            ("LIFT.X_BOUND", self.lift.x_bound),
            ("LIFT.Y_BOUND", self.lift.y_bound),
            ("LIFT.Z_BOUND", self.lift.z_bound),
            ("LIFT.D_BOUND", self.lift.d_bound),
        ] {
            if !b.iter().all(|v| v.is_finite()) {
                return Err(Error::config(key, "values must be finite"));
            }
            if b[2] <= 0.0 {
                return Err(Error::config(
                    key,
                    format!("resolution {} must be positive", b[2]),
                ));
            }
            if b[1] <= b[0] {
                return Err(Error::config(key, "end must be greater than start"));
            }
        }
        let (x, y, z) = self.bev_dimension();
        if x == 0 || y == 0 || z == 0 {
            return Err(Error::config("LIFT.X_BOUND", "the BEV grid has no cells"));
        }
        if x.saturating_mul(y) > MAX_GRID_CELLS || z > 64 {
            return Err(Error::config(
                "LIFT.X_BOUND",
                format!("BEV grid {x} x {y} x {z} is too large (at most {MAX_GRID_CELLS} cells)"),
            ));
        }
        let d = self.depth_bins();
        if d == 0 || d > MAX_DEPTH_BINS {
            return Err(Error::config(
                "LIFT.D_BOUND",
                format!("{d} depth bins (expected 1..={MAX_DEPTH_BINS})"),
            ));
        }
        let (h, w) = self.image.final_dim;
        let ds = self.encoder.downsample;
        if ds != 8 && ds != 16 {
            return Err(Error::config(
                "MODEL.ENCODER.DOWNSAMPLE",
                format!("downsample factor {ds} not handled (expected 8 or 16)"),
            ));
        }
        if h < 2 * ds || w < 2 * ds || h.saturating_mul(w) > MAX_IMAGE_PIXELS {
            return Err(Error::config(
                "IMAGE.FINAL_DIM",
                format!("image {h} x {w} out of range"),
            ));
        }
        if h % (2 * ds) != 0 || w % (2 * ds) != 0 {
            return Err(Error::config(
                "IMAGE.FINAL_DIM",
                format!(
                    "image {h} x {w}: both sides must be multiples of {} for the encoder's upsampling concat",
                    2 * ds
                ),
            ));
        }
        if self.encoder.out_channels == 0 || self.encoder.out_channels > 4096 {
            return Err(Error::config("MODEL.ENCODER.OUT_CHANNELS", "out of range"));
        }
        if !(self.image.resize_scale > 0.0 && self.image.resize_scale.is_finite()) {
            return Err(Error::config("IMAGE.RESIZE_SCALE", "must be positive"));
        }
        if self.stconv.num_features.is_empty()
            || self.stconv.num_features.iter().any(|&f| f == 0 || f > 4096)
        {
            return Err(Error::config(
                "MODEL.STCONV.NUM_FEATURES",
                "expected a non-empty list of positive sizes",
            ));
        }
        if self.stconv.num_blocks == 0 || self.stconv.num_blocks > 64 {
            return Err(Error::config("MODEL.STCONV.NUM_BLOCKS", "must be 1..=64"));
        }
        if self.stconv.latent_dim < 4 {
            return Err(Error::config(
                "MODEL.STCONV.LATENT_DIM",
                "must be at least 4 (the heads divide it by 4)",
            ));
        }
        if self.semantic_seg_weights.len() < 2 {
            return Err(Error::config(
                "SEMANTIC_SEG.WEIGHTS",
                "need at least 2 classes (background, vehicle)",
            ));
        }
        Ok(())
    }

    /// (X, Y, Z) cells, as upstream `calculate_birds_eye_view_parameters` (truncation).
    pub fn bev_dimension(&self) -> (usize, usize, usize) {
        let f = |b: [f64; 3]| {
            let v = (b[1] - b[0]) / b[2];
            if v.is_finite() && v > 0.0 && v < 1e9 {
                v as usize
            } else {
                0
            }
        };
        (
            f(self.lift.x_bound),
            f(self.lift.y_bound),
            f(self.lift.z_bound),
        )
    }

    /// Number of depth bins: `len(torch.arange(*D_BOUND))`.
    pub fn depth_bins(&self) -> usize {
        let [a, b, s] = self.lift.d_bound;
        let n = ((b - a) / s).ceil();
        if n.is_finite() && n > 0.0 && n < 1e9 {
            n as usize
        } else {
            0
        }
    }

    /// Output frames of the network: t-1, t=0 and the future.
    pub fn output_frames(&self) -> usize {
        self.n_future_frames + 2
    }

    /// Segmentation classes (2: background, vehicle).
    pub fn n_classes(&self) -> usize {
        self.semantic_seg_weights.len()
    }

    /// Spatial extent in metres (`X_BOUND[1]`, `Y_BOUND[1]`), used by the warp and the NMS kernel.
    pub fn spatial_extent(&self) -> (f64, f64) {
        (self.lift.x_bound[1], self.lift.y_bound[1])
    }

    /// Feature-map size at the encoder output.
    pub fn feature_dim(&self) -> (usize, usize) {
        let (h, w) = self.image.final_dim;
        (h / self.encoder.downsample, w / self.encoder.downsample)
    }

    /// Cameras per timestep.
    pub fn n_cameras(&self) -> usize {
        self.image.names.len()
    }

    /// The configuration as upstream-style nested JSON (the keys this engine uses).
    pub fn to_json(&self) -> Value {
        let mut c = self.clone();
        let mut out = Value::Object(Default::default());
        for (key, slot) in c.slots() {
            let mut v = &mut out;
            let mut parts = key.split('.').peekable();
            while let Some(part) = parts.next() {
                let obj = match v {
                    Value::Object(m) => m,
                    _ => break,
                };
                if parts.peek().is_none() {
                    obj.insert(part.to_string(), slot.value());
                    break;
                }
                v = obj
                    .entry(part.to_string())
                    .or_insert_with(|| Value::Object(Default::default()));
            }
        }
        out
    }

    /// Every upstream key this engine reads or writes, with the field it maps to: the one list
    /// both [`Config::from_json`] and [`Config::to_json`] go through.
    fn slots(&mut self) -> [(&'static str, Slot<'_>); 21] {
        [
            (
                "TIME_RECEPTIVE_FIELD",
                Slot::Usize(&mut self.time_receptive_field),
            ),
            ("N_FUTURE_FRAMES", Slot::Usize(&mut self.n_future_frames)),
            ("IMAGE.FINAL_DIM", Slot::Dim2(&mut self.image.final_dim)),
            (
                "IMAGE.RESIZE_SCALE",
                Slot::F64(&mut self.image.resize_scale),
            ),
            ("IMAGE.TOP_CROP", Slot::Usize(&mut self.image.top_crop)),
            (
                "IMAGE.ORIGINAL_HEIGHT",
                Slot::Usize(&mut self.image.original_height),
            ),
            (
                "IMAGE.ORIGINAL_WIDTH",
                Slot::Usize(&mut self.image.original_width),
            ),
            ("IMAGE.NAMES", Slot::Strs(&mut self.image.names)),
            ("LIFT.X_BOUND", Slot::Bound(&mut self.lift.x_bound)),
            ("LIFT.Y_BOUND", Slot::Bound(&mut self.lift.y_bound)),
            ("LIFT.Z_BOUND", Slot::Bound(&mut self.lift.z_bound)),
            ("LIFT.D_BOUND", Slot::Bound(&mut self.lift.d_bound)),
            ("MODEL.ENCODER.NAME", Slot::Encoder(&mut self.encoder.name)),
            (
                "MODEL.ENCODER.DOWNSAMPLE",
                Slot::Usize(&mut self.encoder.downsample),
            ),
            (
                "MODEL.ENCODER.OUT_CHANNELS",
                Slot::Usize(&mut self.encoder.out_channels),
            ),
            (
                "MODEL.ENCODER.USE_DEPTH_DISTRIBUTION",
                Slot::Bool(&mut self.encoder.use_depth_distribution),
            ),
            (
                "MODEL.STCONV.LATENT_DIM",
                Slot::Usize(&mut self.stconv.latent_dim),
            ),
            (
                "MODEL.STCONV.NUM_FEATURES",
                Slot::Usizes(&mut self.stconv.num_features),
            ),
            (
                "MODEL.STCONV.NUM_BLOCKS",
                Slot::Usize(&mut self.stconv.num_blocks),
            ),
            (
                "MODEL.STCONV.INPUT_EGOPOSE",
                Slot::Bool(&mut self.stconv.input_egopose),
            ),
            (
                "SEMANTIC_SEG.WEIGHTS",
                Slot::F64s(&mut self.semantic_seg_weights),
            ),
        ]
    }
}

/// A config field, typed as its upstream key's value.
enum Slot<'a> {
    Usize(&'a mut usize),
    F64(&'a mut f64),
    Bool(&'a mut bool),
    /// `[height, width]`.
    Dim2(&'a mut (usize, usize)),
    /// `[start, end, step]`.
    Bound(&'a mut [f64; 3]),
    Usizes(&'a mut Vec<usize>),
    F64s(&'a mut Vec<f64>),
    Strs(&'a mut Vec<String>),
    Encoder(&'a mut EncoderName),
}

impl Slot<'_> {
    /// Sets the field from `key` when present; a wrong type or length is an error naming it.
    fn read(self, r: &Reader<'_>, key: &str) -> Result<()> {
        match self {
            Slot::Usize(f) => r.usize(key)?.map(|x| *f = x),
            Slot::F64(f) => r.f64(key)?.map(|x| *f = x),
            Slot::Bool(f) => r.bool(key)?.map(|x| *f = x),
            Slot::Dim2(f) => match r.usize_vec(key)? {
                Some(x) if x.len() != 2 => {
                    return Err(Error::config(key, "expected [height, width]"))
                }
                Some(x) => {
                    *f = (x[0], x[1]);
                    Some(())
                }
                None => None,
            },
            Slot::Bound(f) => match r.f64_vec(key)? {
                Some(x) if x.len() != 3 => {
                    return Err(Error::config(key, "expected [start, end, step]"))
                }
                Some(x) => {
                    *f = [x[0], x[1], x[2]];
                    Some(())
                }
                None => None,
            },
            Slot::Usizes(f) => r.usize_vec(key)?.map(|x| *f = x),
            Slot::F64s(f) => r.f64_vec(key)?.map(|x| *f = x),
            Slot::Strs(f) => r.str_vec(key)?.map(|x| *f = x),
            Slot::Encoder(f) => match r.str(key)? {
                Some(x) => {
                    *f = EncoderName::parse(&x)?;
                    Some(())
                }
                None => None,
            },
        };
        Ok(())
    }

    fn value(&self) -> Value {
        match self {
            Slot::Usize(f) => json!(**f),
            Slot::F64(f) => json!(**f),
            Slot::Bool(f) => json!(**f),
            Slot::Dim2(f) => json!([f.0, f.1]),
            Slot::Bound(f) => json!(**f),
            Slot::Usizes(f) => json!(**f),
            Slot::F64s(f) => json!(**f),
            Slot::Strs(f) => json!(**f),
            Slot::Encoder(f) => json!(f.as_str()),
        }
    }
}

/// Looks up dotted keys in nested JSON; absent keys are `None`, wrong types are errors.
struct Reader<'a>(&'a Value);

impl Reader<'_> {
    fn get(&self, key: &str) -> Option<&Value> {
        let mut v = self.0;
        for part in key.split('.') {
            v = v.get(part)?;
        }
        if v.is_null() {
            None
        } else {
            Some(v)
        }
    }
    fn f64(&self, key: &str) -> Result<Option<f64>> {
        self.get(key)
            .map(|v| {
                v.as_f64()
                    .ok_or_else(|| Error::config(key, format!("expected a number, found {v}")))
            })
            .transpose()
    }
    fn usize(&self, key: &str) -> Result<Option<usize>> {
        self.get(key).map(|v| as_usize(key, v)).transpose()
    }
    fn bool(&self, key: &str) -> Result<Option<bool>> {
        self.get(key)
            .map(|v| {
                v.as_bool()
                    .ok_or_else(|| Error::config(key, format!("expected true/false, found {v}")))
            })
            .transpose()
    }
    fn str(&self, key: &str) -> Result<Option<String>> {
        self.get(key)
            .map(|v| {
                v.as_str()
                    .map(|s| s.to_string())
                    .ok_or_else(|| Error::config(key, format!("expected a string, found {v}")))
            })
            .transpose()
    }
    fn array(&self, key: &str) -> Result<Option<&Vec<Value>>> {
        self.get(key)
            .map(|v| {
                v.as_array()
                    .ok_or_else(|| Error::config(key, format!("expected a list, found {v}")))
            })
            .transpose()
    }
    fn f64_vec(&self, key: &str) -> Result<Option<Vec<f64>>> {
        self.array(key)?
            .map(|a| {
                a.iter()
                    .map(|v| {
                        v.as_f64().ok_or_else(|| {
                            Error::config(key, format!("expected numbers, found {v}"))
                        })
                    })
                    .collect()
            })
            .transpose()
    }
    fn usize_vec(&self, key: &str) -> Result<Option<Vec<usize>>> {
        self.array(key)?
            .map(|a| a.iter().map(|v| as_usize(key, v)).collect())
            .transpose()
    }
    fn str_vec(&self, key: &str) -> Result<Option<Vec<String>>> {
        self.array(key)?
            .map(|a| {
                a.iter()
                    .map(|v| {
                        v.as_str().map(|s| s.to_string()).ok_or_else(|| {
                            Error::config(key, format!("expected strings, found {v}"))
                        })
                    })
                    .collect()
            })
            .transpose()
    }
}

fn as_usize(key: &str, v: &Value) -> Result<usize> {
    if let Some(u) = v.as_u64() {
        return usize::try_from(u).map_err(|_| Error::config(key, "value too large"));
    }
    // Upstream configs sometimes carry integral floats (e.g. 8.0).
    if let Some(f) = v.as_f64() {
        if f >= 0.0 && f.fract() == 0.0 && f < 1e12 {
            return Ok(f as usize);
        }
    }
    Err(Error::config(
        key,
        format!("expected a non-negative integer, found {v}"),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_have_published_grids() {
        assert_eq!(Config::long().bev_dimension(), (200, 200, 1));
        assert_eq!(Config::short().bev_dimension(), (200, 200, 1));
        assert_eq!(Config::long().depth_bins(), 48);
    }

    #[test]
    fn wrong_type_names_key() {
        let e = Config::from_json_str(r#"{"LIFT": {"X_BOUND": "wide"}}"#).unwrap_err();
        assert!(e.to_string().contains("LIFT.X_BOUND"), "{e}");
        let e = Config::from_json_str(r#"{"MODEL": {"ENCODER": {"NAME": "resnet"}}}"#).unwrap_err();
        assert!(e.to_string().contains("MODEL.ENCODER.NAME"), "{e}");
    }

    #[test]
    fn unknown_keys_ignored_and_bad_values_refused() {
        let c = Config::from_json_str(r#"{"FOO": 1, "LIFT": {"BAR": 2}}"#).unwrap();
        assert_eq!(c, Config::long());
        let e = Config::from_json_str(r#"{"LIFT": {"X_BOUND": [-50, 50, -0.5]}}"#).unwrap_err();
        assert!(e.to_string().contains("positive"), "{e}");
        let e =
            Config::from_json_str(r#"{"LIFT": {"X_BOUND": [-50000, 50000, 0.001]}}"#).unwrap_err();
        assert!(e.to_string().contains("too large"), "{e}");
    }
}
