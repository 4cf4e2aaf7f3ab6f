//! Sharded evaluation: which scenes a process takes ([`Shard`]), what its numbers are of
//! ([`Identity`]), its per-window accumulators ([`State`], written atomically, resumable), and
//! the merge of shard states into one run's report ([`merge`]).

use super::Report;
use crate::config::Config;
use crate::error::{Error, Result};
use crate::metrics::{IouMetric, PanopticMetric};
use std::path::Path;

/// Which part of a split one process evaluates: whole scenes, taken round-robin in the split's
/// sorted scene order (scene run k belongs to shard k mod count), so every shard gets a similar
/// mix of scene lengths and the assignment depends only on the dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Shard {
    /// This shard, 0-based.
    pub index: usize,
    /// Shards in all.
    pub count: usize,
}

impl Shard {
    /// The whole split.
    pub fn all() -> Shard {
        Shard { index: 0, count: 1 }
    }

    /// `I/N` with 0 <= I < N.
    pub fn parse(s: &str) -> Result<Shard> {
        let bad = || Error::input(format!("--shard {s}"), "expected I/N with 0 <= I < N");
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        Shard::new(index, count).ok_or_else(bad)
    }

    /// Shard `index` of `count`, or None unless 0 <= index < count.
    pub fn new(index: usize, count: usize) -> Option<Shard> {
        (count > 0 && index < count).then_some(Shard { index, count })
    }

    /// The shard a cluster engine's environment names, if any: a Slurm job array
    /// (`SLURM_ARRAY_TASK_ID` - `SLURM_ARRAY_TASK_MIN` of `SLURM_ARRAY_TASK_COUNT`) or a
    /// Kubernetes Indexed Job (`JOB_COMPLETION_INDEX`, of `num_shards` = `--num-shards`).
    pub fn from_env(
        env: &dyn Fn(&str) -> Option<String>,
        num_shards: Option<usize>,
    ) -> Result<Option<Shard>> {
        let num = |k: &str| -> Result<Option<usize>> {
            match env(k) {
                None => Ok(None),
                Some(v) => v.trim().parse().map(Some).map_err(|_| {
                    Error::input(format!("environment {k}"), format!("{v:?} is not a count"))
                }),
            }
        };
        if let Some(id) = num("SLURM_ARRAY_TASK_ID")? {
            let min = num("SLURM_ARRAY_TASK_MIN")?.unwrap_or(0);
            let count = match num_shards {
                Some(n) => n,
                None => num("SLURM_ARRAY_TASK_COUNT")?.ok_or_else(|| {
                    Error::input(
                        "environment SLURM_ARRAY_TASK_COUNT",
                        "missing (or give --num-shards)",
                    )
                })?,
            };
            let index = id.checked_sub(min).ok_or_else(|| {
                Error::input(
                    "environment SLURM_ARRAY_TASK_ID",
                    "below SLURM_ARRAY_TASK_MIN",
                )
            })?;
            return Shard::new(index, count).map(Some).ok_or_else(|| {
                Error::input(
                    "environment SLURM_ARRAY_TASK_ID",
                    format!("task {index} (from the array's first) is not below the count {count}"),
                )
            });
        }
        if let Some(index) = num("JOB_COMPLETION_INDEX")? {
            let count = num_shards.ok_or_else(|| {
                Error::input(
                    "--num-shards",
                    "needed with JOB_COMPLETION_INDEX (the Job's completions)",
                )
            })?;
            return Shard::new(index, count).map(Some).ok_or_else(|| {
                Error::input(
                    "environment JOB_COMPLETION_INDEX",
                    format!("{index} is not below --num-shards {count}"),
                )
            });
        }
        Ok(None)
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// What a state's numbers are of: states merge only when all of this is equal.
#[derive(Debug, Clone, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Identity {
    /// SHA-256 of the weights file's bytes.
    pub weights_sha256: String,
    /// SHA-256 of the effective configuration (its JSON form).
    pub config_sha256: String,
    /// The nuScenes version (`v1.0-trainval`, ...).
    pub version: String,
    /// The split's name, or `scenes:<names>` for an explicit scene list.
    pub split: String,
    /// The products' precision as run (`f32`, `bf16`, `f16`): their numbers differ, so shards of
    /// different precisions do not merge. States written before it existed were f32.
    #[serde(default = "f32_name")]
    pub precision: String,
}

fn f32_name() -> String {
    "f32".into()
}

impl Identity {
    /// The identity of a run: the hashes of its weights file (read here) and config, and the
    /// rest as given.
    pub fn new(
        weights: &Path,
        cfg: &Config,
        (version, split): (&str, &str),
        precision: crate::runtime::Precision,
    ) -> Result<Identity> {
        let bytes = std::fs::read(weights).map_err(|e| Error::io(weights, e))?;
        Ok(Identity {
            weights_sha256: sha256_hex(&bytes),
            config_sha256: sha256_hex(cfg.to_json().to_string().as_bytes()),
            version: version.into(),
            split: split.into(),
            precision: precision.name().into(),
        })
    }
}

/// The lowercase hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// One evaluated window's accumulators: what a shard's state keeps.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct WindowScore {
    /// Position among all the split's windows (upstream's dataset order).
    pub index: usize,
    /// Its present sample's token.
    pub sample: String,
    /// Its IoU accumulator.
    pub iou: IouMetric,
    /// Its panoptic accumulator (with the addends the merge replays).
    pub panoptic: PanopticMetric,
}

/// The state file's format tag.
pub const STATE_FORMAT: &str = "powerbev-eval-state/1";

/// A (shard's) evaluation state: the upstream metrics' accumulators per window, so states of
/// disjoint shards fold into exactly one run's numbers ([`merge`]).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct State {
    /// [`STATE_FORMAT`].
    pub format: String,
    /// What the windows were evaluated with.
    #[serde(flatten)]
    pub identity: Identity,
    /// The shard.
    pub shard: Shard,
    /// Windows in the whole split.
    pub split_windows: usize,
    /// Windows in this shard.
    pub shard_windows: usize,
    /// Seconds spent evaluating (summed over resumed runs).
    pub seconds: f64,
    /// The windows evaluated so far, in evaluation order.
    pub windows: Vec<WindowScore>,
}

impl State {
    /// Whether every window of the shard is in.
    pub fn complete(&self) -> bool {
        self.windows.len() == self.shard_windows
    }

    /// Reads a state file (an error names it).
    pub fn read(path: &Path) -> Result<State> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let s: State = serde_json::from_str(&text)
            .map_err(|e| Error::format(path, format!("not an evaluation state: {e}")))?;
        if s.format != STATE_FORMAT {
            return Err(Error::format(
                path,
                format!("state format {:?}, expected {STATE_FORMAT:?}", s.format),
            ));
        }
        Ok(s)
    }

    /// Writes the state atomically.
    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string(self).map_err(|e| Error::Internal(e.to_string()))?;
        crate::io::tensors::write_atomic(path, text.as_bytes())
    }
}

pub(super) fn check_resumable(
    prev: &State,
    id: &Identity,
    shard: Shard,
    split_windows: usize,
) -> Result<()> {
    let item = "--skip-existing: the existing state";
    if &prev.identity != id {
        return Err(Error::input(item, mismatch(&prev.identity, id)));
    }
    if prev.shard != shard || prev.split_windows != split_windows {
        return Err(Error::input(
            item,
            format!(
                "is of shard {} over {} windows, this run is shard {shard} over {split_windows}",
                prev.shard, prev.split_windows
            ),
        ));
    }
    Ok(())
}

fn mismatch(a: &Identity, b: &Identity) -> String {
    let mut d = Vec::new();
    if a.weights_sha256 != b.weights_sha256 {
        d.push(format!(
            "other weights (sha256 {} vs {})",
            &a.weights_sha256[..12.min(a.weights_sha256.len())],
            &b.weights_sha256[..12.min(b.weights_sha256.len())]
        ));
    }
    if a.config_sha256 != b.config_sha256 {
        d.push("another config".into());
    }
    if a.precision != b.precision {
        d.push(format!("precision {} vs {}", a.precision, b.precision));
    }
    if a.version != b.version || a.split != b.split {
        d.push(format!(
            "{} {} vs {} {}",
            a.version, a.split, b.version, b.split
        ));
    }
    d.join(", ")
}

/// Merges shard states (named for messages) into one report. Refused: states of other
/// weights, config, version or split than the first, of differently sized splits, sharing a
/// window, or (unless `allow_partial`) not covering the split.
pub fn merge(states: &[(String, State)], allow_partial: bool) -> Result<Report> {
    let Some((name0, s0)) = states.first() else {
        return Err(Error::input("--merge", "no state files given"));
    };
    let mut seen: std::collections::HashMap<usize, &str> = std::collections::HashMap::new();
    for (name, s) in states {
        if s.identity != s0.identity {
            return Err(Error::input(
                format!("state {name}"),
                format!(
                    "does not match {name0}: {}",
                    mismatch(&s.identity, &s0.identity)
                ),
            ));
        }
        if s.split_windows != s0.split_windows {
            return Err(Error::input(
                format!("state {name}"),
                format!(
                    "counts {} windows in the split, {name0} {}",
                    s.split_windows, s0.split_windows
                ),
            ));
        }
        for w in &s.windows {
            if w.index >= s.split_windows {
                return Err(Error::input(
                    format!("state {name}"),
                    format!("window {} beyond the split's {}", w.index, s.split_windows),
                ));
            }
            if let Some(other) = seen.insert(w.index, name) {
                return Err(Error::input(
                    format!("state {name}"),
                    format!(
                        "sample {} is also in {other} (overlapping shards)",
                        w.sample
                    ),
                ));
            }
        }
    }
    if !allow_partial && seen.len() != s0.split_windows {
        return Err(Error::input(
            "--merge",
            format!(
                "the states cover {} of the split's {} windows (missing shards or unfinished \
                 runs; --allow-partial to merge anyway)",
                seen.len(),
                s0.split_windows
            ),
        ));
    }
    let all: Vec<State> = states.iter().map(|(_, s)| s.clone()).collect();
    Ok(Report::from_states(&all))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env<'a>(vars: &'a [(&'a str, &'a str)]) -> impl Fn(&str) -> Option<String> + 'a {
        move |k| {
            vars.iter()
                .find(|(n, _)| *n == k)
                .map(|(_, v)| v.to_string())
        }
    }

    #[test]
    fn shard_from_the_command_line_and_cluster_environments() {
        assert_eq!(Shard::parse("1/4").unwrap(), Shard { index: 1, count: 4 });
        for bad in ["4/4", "1", "a/2", "0/0", "-1/2"] {
            assert!(Shard::parse(bad).is_err(), "{bad}");
        }
        assert_eq!(Shard::from_env(&env(&[]), None).unwrap(), None);
        // Slurm arrays may start anywhere: `--array=1-3` is shards 0..3.
        let slurm = [
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_MIN", "1"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ];
        assert_eq!(
            Shard::from_env(&env(&slurm), None).unwrap(),
            Shard::new(2, 3)
        );
        let over = [
            ("SLURM_ARRAY_TASK_ID", "3"),
            ("SLURM_ARRAY_TASK_COUNT", "3"),
        ];
        assert!(Shard::from_env(&env(&over), None).is_err());
        let k8s = [("JOB_COMPLETION_INDEX", "5")];
        assert_eq!(
            Shard::from_env(&env(&k8s), Some(8)).unwrap(),
            Shard::new(5, 8)
        );
        assert!(Shard::from_env(&env(&k8s), None).is_err());
        assert!(Shard::from_env(&env(&k8s), Some(5)).is_err());
        assert!(Shard::from_env(&env(&[("JOB_COMPLETION_INDEX", "x")]), Some(2)).is_err());
    }
}
