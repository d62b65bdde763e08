//! `runtime eval` as a library job: the protocol's numbers agree with what export/ recorded for
//! the same model, and `--draw` writes a picture and an attention page per episode.

use std::path::{Path, PathBuf};

use sailnav::eval::{eval_model, EvalOptions};
use sailnav::sail::{sail_dir, Sail};
use sailnav::world::{replay, Split};

fn model(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models").join(name)
}

#[test]
fn eval_reproduces_the_success_export_recorded() {
    let sail = Sail::load(&sail_dir(None)).unwrap();
    for (name, beam) in [("lo-l", 10), ("vg-l", 1)] {
        let opts = EvalOptions { model: model(name), split: Split::Test, beam, heldout: None, limit: None, attention: false, progress: false, frames: None, perturb: None };
        let r = eval_model(&sail, &opts).unwrap();
        assert_eq!(r.episodes_run, 535, "{name}: the test half of l has 535 episodes");
        let recorded = r.reference_success.expect("training.json records test success for K = 1 and 10");
        // At most 0.5 % of episodes may differ from floating-point near-ties.
        assert!((r.success - recorded).abs() <= 0.5, "{name} K={beam}: {:.2} % here, {recorded:.2} % in export/", r.success);
        for e in &r.episodes {
            // The final pose is where the answer's actions lead on the map, and success is
            // the paper's: that pose is the goal's position and heading.
            let route = replay(sail.map(&e.map).unwrap(), e.start, &e.actions).unwrap();
            assert_eq!(*route.last().unwrap(), e.final_pose, "{name} {}", e.id);
            let (f, g) = (e.final_pose, e.goal);
            assert_eq!(e.success, (f.x, f.y, f.heading) == (g.x, g.y, g.heading), "{name} {}", e.id);
            assert_eq!(e.position_success, (f.x, f.y) == (g.x, g.y), "{name} {}", e.id);
            assert!(e.actions.len() <= 30 && !e.actions.is_empty());
            assert_eq!(e.finished, e.actions.last() == Some(&sailnav::world::Action::Stop));
        }
    }
}

#[test]
fn draw_writes_a_picture_and_an_attention_page_per_episode() {
    let sail = Sail::load(&sail_dir(None)).unwrap();
    let dir = std::env::temp_dir().join(format!("sailnav-draw-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    let opts = EvalOptions { model: model("vg-jelly"), split: Split::Dev, beam: 10, heldout: None, limit: Some(2), attention: true, progress: false, frames: None, perturb: None };
    let r = eval_model(&sail, &opts).unwrap();
    sailnav::report::draw_episodes(&sail, &dir, &r).unwrap();
    for e in &r.episodes {
        let png = image::open(dir.join(format!("{}-{}.png", e.map, e.id))).unwrap();
        assert!(png.width() > 100 && png.height() > 100);
        let html = std::fs::read_to_string(dir.join(format!("{}-{}.html", e.map, e.id))).unwrap();
        // One attention row per action of the answer, over the instruction's words.
        assert_eq!(html.matches("<tr><td>").count(), e.actions.len());
        assert!(html.contains(&e.text));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_three_frame_observers_agree() {
    use sailnav::observe::{Observation, Observer, PngFolder, Rendered};
    let sail = Sail::load(&sail_dir(None)).unwrap();
    let map = sail.map("l").unwrap();
    let dir = std::env::temp_dir().join(format!("sailnav-png-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    sailnav::render::render_map_job(map, &dir, 64, 0, 0).unwrap();
    let mut png = PngFolder::new(&dir, 64);
    let mut rendered = Rendered::new(map, 64);
    let mut model = sailnav::model::Model::load(&model("vg-l"), 1).unwrap();
    let mut atlas = sailnav::atlas::Atlas::build(&mut model, map).unwrap();
    let f4 = 4 * model.feature_width();
    for n in map.nodes.iter().step_by(7) {
        for h in sailnav::pose::Heading::ALL {
            let pose = sailnav::pose::Pose::new(n.x, n.y, h);
            let (Observation::Frames(a), Observation::Frames(b)) = (png.observe(pose).unwrap(), rendered.observe(pose).unwrap()) else { panic!("frames expected") };
            assert!(a == b, "PNG files and the renderer disagree at {pose}");
            let mut feats = vec![0.0; f4];
            model.backbone_features(a, &mut feats).unwrap();
            let Observation::Features(x) = atlas.observe(pose).unwrap() else { panic!("features expected") };
            assert_eq!(x, feats.as_slice(), "the atlas disagrees with the backbone at {pose}");
        }
    }
    // A pose off the map is an error naming it, not a panic.
    let off = sailnav::pose::Pose::new(-3, -3, sailnav::pose::Heading::North);
    assert!(format!("{:#}", png.observe(off).err().unwrap()).contains("-3_-3_0.png"));
    assert!(format!("{:#}", atlas.observe(off).err().unwrap()).contains("(-3, -3, 0)"));
    let _ = std::fs::remove_dir_all(&dir);
}
