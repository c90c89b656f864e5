//! The run-config flags that `cogmap train`, `learner` and `actor` share, and `cogmap presets`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use cogmap_experiments::Preset;
use cogmap_experiments::config::{self, Set, Source};

/// Where a run's preset comes from, and what changes in it.
#[derive(Args, Debug, Clone, Default)]
pub struct ConfigArgs {
    /// The preset (`cogmap presets` lists them).
    #[arg(long, default_value = "quick", conflicts_with = "config")]
    pub preset: String,
    /// A run config in TOML: `cogmap presets show NAME` prints one, and every run writes its own
    /// to DIR/config.toml.
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// Change one key of the preset (repeatable), e.g. `--set learner.a3c.gamma=0.95`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub sets: Vec<String>,
    /// A constant learning rate (`learner.lr`).
    #[arg(long)]
    pub lr: Option<f64>,
    /// The discount (`learner.a3c.gamma`).
    #[arg(long)]
    pub gamma: Option<f64>,
    /// The entropy bonus's weight (`learner.a3c.entropy_coef`).
    #[arg(long)]
    pub entropy_coef: Option<f64>,
    /// The value loss's weight (`learner.a3c.value_coef`).
    #[arg(long)]
    pub value_coef: Option<f64>,
    /// Steps per chunk (`chunk_steps`).
    #[arg(long)]
    pub chunk_steps: Option<u64>,
}

impl ConfigArgs {
    /// Where the config starts.
    pub fn source(&self) -> Source {
        match &self.config {
            Some(path) => Source::File(path.clone()),
            None => Source::Preset(self.preset.clone()),
        }
    }

    /// The overrides: the flags' first, then `--set`'s in order, then `extra`'s (a command's own
    /// flags that stand for keys).
    pub fn sets(&self, extra: &[(&str, Option<toml::Value>)]) -> Result<Vec<Set>> {
        let mut sets = Vec::new();
        if let Some(lr) = self.lr {
            let mut t = toml::Table::new();
            t.insert("kind".into(), "constant".into());
            t.insert("lr".into(), lr.into());
            sets.push(Set::new("learner.lr", toml::Value::Table(t)));
        }
        for (key, v) in [
            ("learner.a3c.gamma", self.gamma),
            ("learner.a3c.entropy_coef", self.entropy_coef),
            ("learner.a3c.value_coef", self.value_coef),
        ] {
            if let Some(v) = v {
                sets.push(Set::new(key, v));
            }
        }
        if let Some(n) = self.chunk_steps {
            sets.push(Set::new("chunk_steps", toml::Value::Integer(to_i64(n)?)));
        }
        for s in &self.sets {
            sets.push(s.parse().with_context(|| format!("--set {s}"))?);
        }
        for (key, v) in extra {
            if let Some(v) = v {
                sets.push(Set::new(key, v.clone()));
            }
        }
        Ok(sets)
    }

    /// The resolved preset (every key checked).
    pub fn resolve(&self, extra: &[(&str, Option<toml::Value>)]) -> Result<Preset> {
        let source = self.source();
        let what = match &source {
            Source::Preset(name) => format!("preset {name}"),
            Source::File(path) => format!("config {}", path.display()),
        };
        config::resolve(&source, &self.sets(extra)?).with_context(|| what)
    }
}

/// A count flag as a TOML integer.
pub fn to_i64(n: u64) -> Result<i64> {
    i64::try_from(n).context("a count beyond 2^63")
}

/// A count flag that stands for a config key.
pub fn int(v: Option<u64>) -> Result<Option<toml::Value>> {
    v.map(|n| to_i64(n).map(toml::Value::Integer)).transpose()
}

/// Arguments of `cogmap presets`.
#[derive(Args, Debug)]
pub struct PresetsArgs {
    #[command(subcommand)]
    what: Option<PresetsWhat>,
}

#[derive(Subcommand, Debug)]
enum PresetsWhat {
    /// Print one preset as a run config (TOML), to edit and pass to --config.
    Show {
        /// The preset's name (also a thesis run, e.g. thesis-s2-gt).
        name: String,
    },
}

/// Runs `cogmap presets`: lists the presets, or prints one as TOML.
pub fn run_presets(args: PresetsArgs) -> Result<()> {
    match args.what {
        None => {
            for (name, about) in Preset::NAMES {
                println!("{name:<12} {about}");
            }
            let runs: Vec<String> = cogmap_experiments::thesis::Study { tiny: false }
                .runs()
                .iter()
                .chain(&cogmap_experiments::thesis::Study { tiny: true }.runs())
                .map(|r| r.name())
                .collect();
            println!("\nThe thesis study's runs, each a preset of its own: {}", runs.join(", "));
            println!(
                "\ncogmap pretrain presets: quick, full (mapper, segmenter, planner: `cogmap pretrain NET --preset P`),\n\
                 ch4 (chapter 4's planner study, Tables 4-1/4-2 and figures: `cogmap pretrain planner --preset ch4`)"
            );
        }
        Some(PresetsWhat::Show { name }) => {
            let preset =
                config::resolve(&Source::Preset(name.clone()), &[]).with_context(|| format!("preset {name}"))?;
            print!("{}", config::to_toml(&preset)?);
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use clap::Parser;

    use super::*;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        args: ConfigArgs,
    }

    #[test]
    fn flags_stand_for_keys_and_come_before_set() {
        let cli = Cli::try_parse_from([
            "x",
            "--preset",
            "tiny",
            "--lr",
            "0.001",
            "--gamma",
            "0.9",
            "--set",
            "learner.a3c.gamma=0.8",
            "--chunk-steps",
            "5",
        ])
        .unwrap();
        let p = cli.args.resolve(&[("seconds", int(Some(9)).unwrap())]).unwrap();
        assert_eq!(p.learner.lr, cogmap_models::optim::LrSchedule::Constant { lr: 0.001 });
        assert_eq!((p.learner.a3c.gamma, p.chunk_steps, p.seconds), (0.8, 5, 9));
        assert!(Cli::try_parse_from(["x", "--preset", "tiny", "--config", "f.toml"]).is_err());
        let e = format!("{:#}", Cli::try_parse_from(["x", "--set", "nokey"]).unwrap().args.resolve(&[]).unwrap_err());
        assert!(e.contains("key=value"), "{e}");
    }
}
