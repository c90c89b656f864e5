//! Run configs: a preset written out as TOML, so that a run can be changed without recompiling
//! and repeated from its own record.
//!
//! A config starts from a named preset or from a file (what `cogmap presets show NAME` prints, or
//! a run's `DIR/config.toml`), then takes `--set key=value` overrides in order (dotted keys:
//! `learner.a3c.gamma=0.95`, `episode.max_steps=200`). Every key, type and range is checked before
//! anything is written: an unknown key, a wrong type or an out-of-range value is refused with the
//! key's name. The resolved config is what a run writes to `DIR/config.toml` and hands to its
//! learner and actors, so that every process of a run builds the same preset.
//!
//! The text is canonical: keys in a fixed order, numbers in their shortest form (an `f32` is
//! written as the `f32` it is, not as its `f64` widening), absent options left out. Writing a
//! config, reading it back and writing it again gives the same bytes.

use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::Serialize;
use serde::de::DeserializeOwned;

use crate::error::{Context, ExperimentError, Result, bail};
use crate::preset::Preset;

/// The file a run writes its resolved config to, in its output directory.
pub const CONFIG_FILE: &str = "config.toml";

/// Where a config starts.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Source {
    /// A named preset (`cogmap presets` lists them).
    Preset(String),
    /// A TOML file holding every field of a preset.
    File(PathBuf),
}

/// One override: `key=value`, the value in TOML syntax (a bare word that is not TOML is taken as
/// a string, so `--set name=mine` works).
#[derive(Clone, Debug, PartialEq)]
pub struct Set {
    /// The dotted key.
    pub key: String,
    /// The new value.
    pub value: toml::Value,
}

impl Set {
    /// The override of `key` by `value`.
    pub fn new(key: &str, value: impl Into<toml::Value>) -> Self {
        Self { key: key.to_string(), value: value.into() }
    }
}

impl FromStr for Set {
    type Err = ExperimentError;

    fn from_str(s: &str) -> Result<Set> {
        let Some((key, value)) = s.split_once('=') else {
            bail!("--set takes key=value, got {s:?}");
        };
        let key = key.trim();
        if key.is_empty() || key.split('.').any(str::is_empty) {
            bail!("--set {s:?}: the key must be a dotted name like learner.a3c.gamma");
        }
        let value = value.trim();
        let parsed = format!("v = {value}")
            .parse::<toml::Table>()
            .ok()
            .and_then(|mut t| t.remove("v"))
            .unwrap_or_else(|| toml::Value::String(value.to_string()));
        Ok(Set { key: key.to_string(), value: parsed })
    }
}

/// `value` as canonical TOML text.
pub fn to_toml<T: Serialize>(value: &T) -> Result<String> {
    let table = to_table(value)?;
    toml::to_string(&table).context("writing the config as TOML")
}

/// `value` as a TOML table. It goes through JSON text so that an `f32` keeps its shortest form
/// (0.9, not 0.8999999761581421), and absent options (JSON null) are left out.
pub fn to_table<T: Serialize>(value: &T) -> Result<toml::Table> {
    let text = serde_json::to_string(value).context("encoding the config")?;
    let mut json: serde_json::Value = serde_json::from_str(&text).context("encoding the config")?;
    drop_nulls(&mut json);
    match toml::Value::try_from(json).context("encoding the config as TOML")? {
        toml::Value::Table(t) => Ok(t),
        other => bail!("a config must be a table, not {}", other.type_str()),
    }
}

fn drop_nulls(v: &mut serde_json::Value) {
    match v {
        serde_json::Value::Object(map) => {
            map.retain(|_, v| !v.is_null());
            map.values_mut().for_each(drop_nulls);
        }
        serde_json::Value::Array(items) => items.iter_mut().for_each(drop_nulls),
        _ => {}
    }
}

/// Sets `set.key` in `table`, creating the last key if it is absent (an option left out); a
/// key that names nothing is refused when the table is read as a preset.
fn apply(table: &mut toml::Table, set: &Set) -> Result<()> {
    let parts: Vec<&str> = set.key.split('.').collect();
    let (last, path) = parts.split_last().context("an empty key")?;
    let mut node = table;
    for (i, part) in path.iter().enumerate() {
        let entry = node.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        node = match entry {
            toml::Value::Table(t) => t,
            _ => {
                return Err(ExperimentError::Config {
                    key: parts[..=i].join("."),
                    message: format!("is not a table, so it has no key {:?}", parts[i + 1]),
                });
            }
        };
    }
    node.insert(last.to_string(), set.value.clone());
    Ok(())
}

/// Reads `table` as a `T`, naming the key of the first problem.
fn from_table<T: DeserializeOwned>(table: toml::Table) -> Result<T> {
    serde_path_to_error::deserialize(table).map_err(|e| ExperimentError::Config {
        key: match e.path().to_string() {
            p if p == "." => "(top level)".to_string(),
            p => p,
        },
        message: e.inner().to_string().trim().to_string(),
    })
}

/// Reads the TOML file `path` as a table.
pub fn read_table(path: &Path) -> Result<toml::Table> {
    let text = std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    text.parse::<toml::Table>().with_context(|| format!("{} is not valid TOML", path.display()))
}

/// A `T` from `table` with `sets` applied in order.
pub fn resolve_table<T: DeserializeOwned>(mut table: toml::Table, sets: &[Set]) -> Result<T> {
    for set in sets {
        apply(&mut table, set)?;
    }
    from_table(table)
}

/// The preset `source` names, with `sets` applied, checked.
pub fn resolve(source: &Source, sets: &[Set]) -> Result<Preset> {
    let table = match source {
        Source::Preset(name) => to_table(&Preset::by_name(name)?)?,
        Source::File(path) => read_table(path)?,
    };
    let preset: Preset = resolve_table(table, sets)?;
    preset.validate()?;
    Ok(preset)
}

/// Writes `value` to `dir/config.toml` atomically and returns the path.
pub fn write<T: Serialize>(dir: &Path, value: &T) -> Result<PathBuf> {
    let text = to_toml(value)?;
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let path = dir.join(CONFIG_FILE);
    cogmap_fs::write_atomic(&path, text.as_bytes()).with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;

    fn set(s: &str) -> Set {
        s.parse().unwrap()
    }

    fn err(source: &Source, sets: &[&str]) -> String {
        let sets: Vec<Set> = sets.iter().map(|s| set(s)).collect();
        resolve(source, &sets).unwrap_err().to_string()
    }

    #[test]
    fn every_named_preset_round_trips_through_toml_byte_for_byte() {
        for name in ["quick", "tiny", "thesis-tiny-s2-gt", "thesis-s1-predicted"] {
            let p = Preset::by_name(name).unwrap();
            let text = to_toml(&p).unwrap();
            let back: Preset = resolve_table(text.parse().unwrap(), &[]).unwrap();
            assert_eq!(back, p, "{name}");
            assert_eq!(to_toml(&back).unwrap(), text, "{name}");
        }
    }

    #[test]
    fn presets_evaluate_under_both_protocols_and_old_configs_under_the_hard_one() {
        use crate::preset::{EvalProtocol, FINAL_EVAL_MAX_STEPS};
        use cogmap_sim::episode::StartRule;
        let quick = Preset::by_name("quick").unwrap();
        assert_eq!(quick.protocols, EvalProtocol::both(FINAL_EVAL_MAX_STEPS));
        let names: Vec<String> = quick.final_protocols().into_iter().map(|p| p.name).collect();
        assert_eq!(names, ["hard", "thesis_calibrated"]);
        assert_eq!(quick.protocols[1].start, StartRule::THESIS);
        assert!(quick.eval.max_steps < FINAL_EVAL_MAX_STEPS, "the periodic evaluation stays short");
        assert!(Preset::by_name("thesis-s2-gt").unwrap().protocols.iter().all(|p| p.max_steps == 1000));
        // a config written before protocols existed: one hard protocol with eval's step limit
        let mut table = to_table(&quick).unwrap();
        table.remove("protocols");
        let old: Preset = resolve_table(table, &[]).unwrap();
        let hard = old.final_protocols();
        assert_eq!((hard.len(), hard[0].start, hard[0].max_steps), (1, StartRule::Hard, quick.eval.max_steps));
        let tiny = Source::Preset("tiny".into());
        let e = err(&tiny, &["protocols=[{name = \"a\", start = \"hard\", max_steps = 0}]"]);
        assert!(e.contains("protocols[0].max_steps"), "{e}");
        let e =
            err(&tiny, &["eval.start={thesis_calibrated = {law = \"geometric\", parameter = 3.0, max_distance = 5}}"]);
        assert!(e.contains("eval.start") && e.contains("parameter"), "{e}");
        let p = resolve(
            &tiny,
            &[set("eval.start={thesis_calibrated = {law = \"power_law\", parameter = 2.0, max_distance = 9}}")],
        )
        .unwrap();
        assert_eq!(p.eval.start.name(), "thesis_calibrated");
    }

    #[test]
    fn f32_values_keep_their_short_form() {
        let text = to_toml(&Preset::by_name("quick").unwrap()).unwrap();
        assert!(!text.contains("99999"), "{text}");
        assert!(!text.contains("00000001"), "{text}");
    }

    #[test]
    fn overrides_change_one_key_and_add_absent_options() {
        let p = resolve(
            &Source::Preset("tiny".into()),
            &[set("learner.a3c.gamma=0.95"), set("episode.max_steps=33"), set("max_frames=5000"), set("name=mine")],
        )
        .unwrap();
        assert_eq!((p.learner.a3c.gamma, p.episode.max_steps, p.max_frames), (0.95, 33, Some(5000)));
        assert_eq!(p.name, "mine");
        let base = Preset::by_name("tiny").unwrap();
        assert_eq!(
            Preset {
                learner: base.learner.clone(),
                episode: base.episode.clone(),
                max_frames: None,
                name: "tiny".into(),
                ..p
            },
            base
        );
    }

    /// The policy's core is chosen from the command line; a run config without the keys (written
    /// before they existed) is the feedforward policy with timeouts bootstrapped.
    #[test]
    fn the_policy_core_and_timeout_bootstrapping_are_config_keys() {
        use cogmap_models::nets::Core;
        let text = to_toml(&Preset::by_name("tiny").unwrap()).unwrap();
        for key in
            ["[learner.policy.core]", "kind = \"feedforward\"", "prev_action = false", "bootstrap_timeouts = true"]
        {
            assert!(text.contains(key), "{key} missing from\n{text}");
        }
        let sets = [
            set("learner.policy.core.kind=gru"),
            set("learner.policy.core.hidden=64"),
            set("learner.policy.prev_action=true"),
            set("learner.bootstrap_timeouts=false"),
        ];
        let p = resolve(&Source::Preset("tiny".into()), &sets).unwrap();
        assert_eq!(p.learner.policy.core, Core::Gru { hidden: 64 });
        assert!(p.learner.policy.prev_action && !p.learner.bootstrap_timeouts);
        assert!(resolve(&Source::Preset("tiny".into()), &sets[..1]).is_err(), "a GRU needs its size");
        let e = err(&Source::Preset("tiny".into()), &["learner.policy.core.kind=lstm"]);
        assert!(e.contains("learner.policy.core"), "{e}");
        let mut old = to_table(&Preset::by_name("tiny").unwrap()).unwrap();
        let learner = old.get_mut("learner").and_then(|l| l.as_table_mut()).unwrap();
        learner.remove("bootstrap_timeouts");
        let policy = learner.get_mut("policy").and_then(|l| l.as_table_mut()).unwrap();
        for k in ["core", "prev_action", "prev_reward"] {
            policy.remove(k);
        }
        let p: Preset = resolve_table(old, &[]).unwrap();
        assert_eq!(p, Preset::by_name("tiny").unwrap());
        // quick itself is recurrent
        let quick = to_toml(&Preset::by_name("quick").unwrap()).unwrap();
        assert!(quick.contains("kind = \"gru\"") && quick.contains("prev_action = true"), "{quick}");
    }

    #[test]
    fn bad_keys_types_and_ranges_are_refused_by_name() {
        let tiny = Source::Preset("tiny".into());
        let e = err(&tiny, &["learner.a3c.gammma=0.9"]);
        assert!(e.contains("learner.a3c") && e.contains("gammma"), "{e}");
        let e = err(&tiny, &["chunk_stepz=3"]);
        assert!(e.contains("chunk_stepz"), "{e}");
        let e = err(&tiny, &["episode.max_steps=\"long\""]);
        assert!(e.contains("episode.max_steps"), "{e}");
        let e = err(&tiny, &["envs_per_actor=0"]);
        assert!(e.contains("envs_per_actor") && e.contains("at least 1"), "{e}");
        let e = err(&tiny, &["train_houses=5"]);
        assert!(e.contains("train_houses") && e.contains("envs_per_actor (4)"), "{e}");
        let e = err(&tiny, &["chunk_steps=1000"]);
        assert!(e.contains("chunk_steps"), "{e}");
        let e = err(&tiny, &["seconds.x=1"]);
        assert!(e.contains("seconds") && e.contains("not a table"), "{e}");
        let e = err(&tiny, &["learner.lr.lr=-1"]);
        assert!(e.contains("learner"), "{e}");
        assert!("novalue".parse::<Set>().is_err());
        assert!("=3".parse::<Set>().is_err());
        assert!("a..b=3".parse::<Set>().is_err());
        assert!(resolve(&Source::Preset("nope".into()), &[]).unwrap_err().to_string().contains("unknown preset"));
    }

    #[test]
    fn files_are_read_written_and_refused_clearly() {
        let dir = tempfile::tempdir().unwrap();
        let p = resolve(&Source::Preset("tiny".into()), &[set("seconds=7")]).unwrap();
        let path = write(dir.path(), &p).unwrap();
        assert_eq!(path, dir.path().join(CONFIG_FILE));
        let again = resolve(&Source::File(path.clone()), &[]).unwrap();
        assert_eq!(again, p);
        let other = tempfile::tempdir().unwrap();
        let path2 = write(other.path(), &again).unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), std::fs::read(path2).unwrap());

        std::fs::write(dir.path().join("bad.toml"), "seconds = [").unwrap();
        let e = resolve(&Source::File(dir.path().join("bad.toml")), &[]).unwrap_err().to_string();
        assert!(e.contains("bad.toml") && e.contains("not valid TOML"), "{e}");
        let e = resolve(&Source::File(dir.path().join("absent.toml")), &[]).unwrap_err().to_string();
        assert!(e.contains("absent.toml"), "{e}");
        std::fs::write(dir.path().join("part.toml"), "name = \"x\"\n").unwrap();
        let e = resolve(&Source::File(dir.path().join("part.toml")), &[]).unwrap_err().to_string();
        assert!(e.contains("missing field"), "{e}");
    }
}
