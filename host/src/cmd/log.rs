//! `humanoid log`: recordings as files. `info` says what a recording holds (topics, types, counts, time span) and
//! whether it is complete; `recover` rewrites a cut one — a killed run's `run.mcap.part`, a copy that stopped
//! half-way — as a complete MCAP (summary and footer) that Foxglove and Python's `mcap.reader.make_reader` open.
//! Every command reads a cut recording up to its damage (with a warning); only those readers need it recovered.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use msgs::{Damage, Recording, topics};
use serde_json::{Value, json};

#[derive(Debug, clap::Args)]
pub struct LogArgs {
    #[command(subcommand)]
    command: LogCommand,
}

#[derive(Debug, clap::Subcommand)]
enum LogCommand {
    /// What a recording holds: topics, types, counts, time span, attachments, and whether it is complete.
    Info {
        #[arg(value_name = "FILE")]
        file: PathBuf,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// Rewrite a cut recording (a killed run's run.mcap.part) as a complete MCAP: every schema, channel, message,
    /// attachment and metadata record before the damage, with zstd chunks, summary and footer.
    Recover {
        #[arg(value_name = "IN")]
        input: PathBuf,
        /// The complete file [default: IN without its `.part`].
        #[arg(long, value_name = "OUT")]
        out: Option<PathBuf>,
        /// Replace OUT when it exists.
        #[arg(long)]
        force: bool,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
}

pub fn run(args: &LogArgs) -> Result<()> {
    match &args.command {
        LogCommand::Info { file, json } => info(file, *json),
        LogCommand::Recover { input, out, force, json } => recover(input, out.as_deref(), *force, *json),
    }
}

fn damage_json(d: Option<&Damage>) -> Value {
    d.map_or(Value::Null, |d| {
        json!({
            "offset": d.offset,
            "file_bytes": d.file_len,
            "messages_before": d.messages,
            "reason": d.reason,
        })
    })
}

fn secs(a: msgs::Stamp, b: msgs::Stamp) -> f64 {
    b.secs_since(a)
}

fn info(file: &Path, as_json: bool) -> Result<()> {
    let rec = Recording::open(file)?;
    let extras = rec.extras()?;
    let registry = |name: &str| topics::spec(name).map(|s| s.type_name);
    if as_json {
        let topics: Vec<Value> = rec
            .topics()
            .iter()
            .map(|t| {
                json!({
                    "topic": t.topic,
                    "type": t.schema_name,
                    "count": t.message_count,
                    "message_encoding": t.message_encoding,
                    "registry_type": registry(&t.topic),
                })
            })
            .collect();
        let attachments: Vec<Value> = extras
            .attachments
            .iter()
            .map(|(name, media, data)| json!({ "name": name, "media_type": media, "bytes": data.len() }))
            .collect();
        let metadata: Vec<&str> = extras.metadata.iter().map(|m| m.0.as_str()).collect();
        let out = json!({
            "file": file.display().to_string(),
            "bytes": rec.file_len(),
            "profile": rec.profile(),
            "library": rec.library(),
            "complete": rec.is_complete(),
            "damage": damage_json(rec.damage()),
            "messages": rec.message_count(),
            "start_ns": rec.start().nanos(),
            "end_ns": rec.end().nanos(),
            "duration_s": secs(rec.start(), rec.end()),
            "topics": topics,
            "attachments": attachments,
            "metadata": metadata,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    let state = if rec.is_complete() {
        "complete (summary and footer)".to_string()
    } else {
        let why = rec.damage().map_or("it has no summary".to_string(), |d| format!("it ends early, {d}"));
        format!(
            "INCOMPLETE: {why}; counted up to there. `humanoid log recover {}` rewrites it as a complete file",
            file.display()
        )
    };
    println!("{}: {} profile, {:.1} MB, {state}", file.display(), rec.profile(), rec.file_len() as f64 / 1e6);
    println!(
        "{} messages over {:.3} s (log time {} .. {} ns)",
        rec.message_count(),
        secs(rec.start(), rec.end()),
        rec.start().nanos(),
        rec.end().nanos()
    );
    let width = rec.topics().iter().map(|t| t.topic.len()).max().unwrap_or(0);
    for t in rec.topics() {
        let note = match registry(&t.topic) {
            Some(want) if want != t.schema_name => format!("  (the registry says {want})"),
            _ => String::new(),
        };
        println!("  {:<width$}  {:>8}  {}{note}", t.topic, t.message_count, t.schema_name);
    }
    for (name, media, data) in &extras.attachments {
        println!("  attachment {name} ({media}, {} bytes)", data.len());
    }
    for (name, entries) in &extras.metadata {
        println!("  metadata {name} ({} entries)", entries.len());
    }
    Ok(())
}

/// IN without its `.part` (`run.mcap.part` -> `run.mcap`); IN itself when it has none.
fn default_out(input: &Path) -> PathBuf {
    match input.to_str().and_then(|s| s.strip_suffix(".part")) {
        Some(stem) if !stem.is_empty() => PathBuf::from(stem),
        _ => input.to_path_buf(),
    }
}

fn recover(input: &Path, out: Option<&Path>, force: bool, as_json: bool) -> Result<()> {
    let output = out.map_or_else(|| default_out(input), Path::to_path_buf);
    if output.exists() && !force {
        let same = output == input;
        bail!(
            "{} exists{}: give --out, or --force to replace it",
            output.display(),
            if same { " (it is the input, which has no .part to drop)" } else { "" }
        );
    }
    let r = msgs::recover(input, &output)?;
    let duration = secs(r.start, r.end);
    if as_json {
        let out = json!({
            "input": input.display().to_string(),
            "output": output.display().to_string(),
            "profile": r.profile,
            "input_complete": r.damage.is_none(),
            "damage": damage_json(r.damage.as_ref()),
            "messages": r.messages,
            "topics": r.topics,
            "schemas": r.schemas,
            "channels": r.channels,
            "attachments": r.attachments,
            "metadata": r.metadata,
            "skipped_records": r.skipped_records,
            "start_ns": r.start.nanos(),
            "end_ns": r.end.nanos(),
            "duration_s": duration,
            "bytes_in": r.bytes_in,
            "bytes_out": r.bytes_out,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
        return Ok(());
    }
    println!(
        "{} -> {}: {} messages on {} topics over {duration:.3} s; attachments: {}, metadata records: {} \
         ({:.1} -> {:.1} MB)",
        input.display(),
        output.display(),
        r.messages,
        r.topics.len(),
        r.attachments,
        r.metadata,
        r.bytes_in as f64 / 1e6,
        r.bytes_out as f64 / 1e6
    );
    match &r.damage {
        Some(d) => println!("the input ends early, {d}: everything before it is kept"),
        None => println!("the input's data read to its end: every message is kept"),
    }
    if r.skipped_records > 0 {
        println!("{} private or unknown records not copied", r.skipped_records);
    }
    let width = r.topics.keys().map(|t| t.len()).max().unwrap_or(0);
    for (topic, n) in &r.topics {
        println!("  {topic:<width$}  {n:>8}");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_default_output_drops_the_part() {
        assert_eq!(default_out(Path::new("logs/run.mcap.part")), PathBuf::from("logs/run.mcap"));
        assert_eq!(default_out(Path::new("run.mcap")), PathBuf::from("run.mcap"));
        assert_eq!(default_out(Path::new(".part")), PathBuf::from(".part"));
    }
}
