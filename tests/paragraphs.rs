//! Paragraphs (issue 11): the splitter against SAIL's own segmentation and its rules, and the
//! paragraph run (each sentence from where the last ended) against an independent replay.

use std::path::{Path, PathBuf};

use sailnav::beam::World;
use sailnav::model::Model;
use sailnav::navigator::Navigator;
use sailnav::paragraph::{self, is_position_label, sentences, End, Segmentation};
use sailnav::sail::{sail_dir, Sail, MAP_NAMES};
use sailnav::tokenizer::tokenize;
use sailnav::world::{replay, Action, Split};

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn sail() -> Sail {
    Sail::load(&sail_dir(None)).unwrap()
}

#[test]
fn splitter_rules() {
    let s: Vec<&str> = sentences("Turn left. . Go forward!Stop?").collect();
    assert_eq!(s, ["Turn left", "Go forward", "Stop"]);
    // Empty pieces (nothing between two dots, punctuation only, a trailing dot) are no sentence.
    assert_eq!(sentences(" .. ,; . ").count(), 0);
    assert_eq!(sentences("go to the sofa.").collect::<Vec<_>>(), ["go to the sofa"]);
    // Position labels are dropped, wherever they are; other short sentences are kept.
    for label in ["This is Position 4", "this is 7", "that is pos 1", "this is p-2", "THIS IS POSTION two"] {
        assert!(is_position_label(label), "{label}");
    }
    for not in ["this is the sofa", "this is position", "position 4", "go to 4", "this is position 4 again", "this was 4"] {
        assert!(!is_position_label(not), "{not}");
    }
    assert_eq!(sentences("Turn left. This is Position 4. Walk on.").collect::<Vec<_>>(), ["Turn left", "Walk on"]);
}

/// The share of paragraphs (with complete P-k) that the splitter splits exactly as SAIL did,
/// computed here from the files: the same sentences with the same words.
#[test]
fn splitter_matches_sails_segmentation() {
    let sail = sail();
    let all = paragraph::load_all(&sail).unwrap();
    let (mut exact, mut compared) = (0, 0);
    for (m, ps) in all.iter().enumerate() {
        assert!(ps.len() > 200, "{}: {} paragraphs", MAP_NAMES[m], ps.len());
        for p in ps {
            let gold: Vec<Vec<String>> = sail.instructions[m]
                .iter()
                .filter(|s| s.id.rsplit_once('-').is_some_and(|(pid, k)| pid == p.id && k.parse::<u32>().is_ok()))
                .map(|s| (s.id.rsplit_once('-').unwrap().1.parse::<u32>().unwrap(), tokenize(&s.text)))
                .collect::<std::collections::BTreeMap<_, _>>()
                .into_values()
                .collect();
            let ks: Vec<u32> = p.gold.iter().map(|(k, _)| *k).collect();
            assert_eq!(p.gold_gaps, gold.is_empty() || ks != (1..=ks.len() as u32).collect::<Vec<_>>(), "{}", p.id);
            if p.gold_gaps {
                continue;
            }
            compared += 1;
            let ours: Vec<Vec<String>> = sentences(&p.text).map(tokenize).collect();
            exact += (ours == gold) as usize;
            assert_eq!(ours == gold, p.split_matches_gold(), "{}", p.id);
        }
    }
    let r = paragraph::splitter_report(&all);
    assert_eq!((r.exact, r.complete), (exact, compared));
    let share = 100.0 * exact as f64 / compared as f64;
    eprintln!("splitter: {exact} of {compared} paragraphs split exactly as SAIL did ({share:.2} %)");
    // Splitting at every dot alone gives about 65 %: the label rule is what SAIL did.
    assert!(share > 95.0, "{share:.2} %");
}

/// Each sentence starts where the one before ended: replaying every sentence's actions from the
/// paragraph's start reaches the reported final pose, each sentence ends with STOP unless the
/// paragraph ended early, and the first sentence's actions are what one instruction alone gives.
#[test]
fn a_paragraph_runs_its_sentences_one_after_the_other() {
    let sail = sail();
    let opts = paragraph::ParagraphOptions { model: root().join("models/lo-grid"), split: Split::Test, beam: 10, heldout: None, limit: Some(12) };
    let reports = paragraph::eval_paragraphs(&sail, &opts).unwrap();
    assert_eq!(reports.len(), 2);
    let map = sail.map("grid").unwrap();
    let model = Model::load(&root().join("models/lo-grid"), 10).unwrap();
    let mut nav = Navigator::new(model).unwrap();
    let mut multi = 0;
    for r in &reports {
        assert_eq!(r.paragraphs_run, 12);
        for p in &r.paragraphs {
            let mut pose = p.start;
            for (k, acts) in p.actions.iter().enumerate() {
                let poses = replay(map, pose, acts).unwrap();
                pose = *poses.last().unwrap();
                let early = p.ended_at == Some(k + 1);
                assert!(acts.last() == Some(&Action::Stop) || (early && p.end == End::MaxSteps), "{} sentence {}: {acts:?}", p.id, k + 1);
            }
            assert_eq!(pose, p.final_pose, "{}", p.id);
            assert_eq!(p.success, p.final_pose == p.goal);
            if p.end == End::Stop {
                assert_eq!(p.actions.len(), p.sentences.len(), "{}", p.id);
            }
            multi += (p.actions.len() > 1) as usize;
            if let Some(first) = p.sentences.first() {
                // Sentence 1 alone, the daemon's way (receding horizon), from the paragraph start.
                nav.begin(first, p.start).unwrap();
                let mut alone = Vec::new();
                while !nav.stopped() {
                    alone.push(nav.step(World::Known(map), &mut sailnav::observe::Blind).unwrap());
                }
                assert_eq!(alone, p.actions[0], "{} sentence 1", p.id);
            }
        }
    }
    assert!(multi > 10, "only {multi} paragraphs ran more than one sentence");
    let gold = &reports[0];
    assert_eq!(gold.segmentation, Segmentation::Gold);
}
