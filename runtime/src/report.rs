//! `eval --draw`: per episode, the map with the gold and the predicted route, and the attention
//! over the instruction's words at every step, so a person can see why an episode failed.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};

use crate::eval::{EpisodeResult, EvalReport};
use crate::sail::{Map, Sail};
use crate::tokenizer::tokenize;
use crate::world::replay;

/// Every episode of an eval report that kept its attention (`EvalOptions::attention`), into `dir`.
pub fn draw_episodes(sail: &Sail, dir: &Path, report: &EvalReport) -> Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("cannot create {}", dir.display()))?;
    for r in &report.episodes {
        draw_episode(dir, sail.map(&r.map)?, r)?;
    }
    Ok(())
}

pub fn draw_episode(dir: &Path, map: &Map, r: &EpisodeResult) -> Result<()> {
    let stem = format!("{}-{}", r.map, r.id);
    let gold = replay(map, r.start, &r.gold)?;
    let predicted = replay(map, r.start, &r.actions)?;
    let png = dir.join(format!("{stem}.png"));
    crate::draw::draw_map(map, Some(&gold), Some(&predicted), 40).save(&png).with_context(|| format!("cannot write {}", png.display()))?;
    let attention = r.attention.as_ref().with_context(|| format!("episode {} was evaluated without its attention (EvalOptions::attention)", r.id))?;
    let words = tokenize(&r.text);
    let mut html = String::new();
    let verdict = if r.success { "success" } else if r.position_success { "right place, wrong heading" } else { "failure" };
    writeln!(html, "<!doctype html><meta charset=utf-8><title>{stem}</title><body style=\"font-family:sans-serif\">")?;
    writeln!(html, "<h2>{} {} — {verdict}</h2><p>{}</p>", r.map, r.id, escape(&r.text))?;
    writeln!(html, "<p>gold: {} <br>ours: {} (log-prob {:.3})</p>", join(&r.gold), join(&r.actions), r.score)?;
    writeln!(html, "<img src=\"{stem}.png\" style=\"image-rendering:pixelated;width:480px\"><p>gold route in red, ours in blue</p>")?;
    writeln!(html, "<table style=\"border-collapse:collapse\"><tr><th>step</th>")?;
    for w in &words {
        write!(html, "<th style=\"padding:2px 4px\">{}</th>", escape(w))?;
    }
    writeln!(html, "</tr>")?;
    for (s, (a, att)) in r.actions.iter().zip(attention).enumerate() {
        write!(html, "<tr><td>{} {a}</td>", s + 1)?;
        for w in att {
            let shade = 255 - (w.clamp(0.0, 1.0) * 255.0) as u8;
            write!(html, "<td style=\"background:rgb(255,{shade},{shade});text-align:center\">{w:.2}</td>")?;
        }
        writeln!(html, "</tr>")?;
    }
    writeln!(html, "</table></body>")?;
    let path = dir.join(format!("{stem}.html"));
    std::fs::write(&path, html).with_context(|| format!("cannot write {}", path.display()))
}

fn join(actions: &[crate::world::Action]) -> String {
    actions.iter().map(|a| a.name()).collect::<Vec<_>>().join(" ")
}

fn escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}
