//! Bad input gives a clear error naming the file and the element, never a panic: a missing SAIL
//! directory, malformed XML, unknown floor or item names, instructions and routes that leave
//! the map, unknown map names on the command line.

use std::path::{Path, PathBuf};
use std::process::Command;

use sailnav::sail::{load_instructions, load_map, parse_instructions, parse_map, sail_dir, Sail};
use sailnav::world::Episode;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sailnav-bad-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(d.join("maps")).unwrap();
    std::fs::create_dir_all(d.join("instructions")).unwrap();
    d
}

const GOOD_MAP: &str = r#"<?xml version="1.0"?>
<map name="Tiny">
  <nodes>
    <node x="1" y="1" item="sofa"></node>
    <node x="2" y="1" item=""></node>
  </nodes>
  <edges>
    <edge node1="1,1" node2="2,1" wall="fish" floor="wood"></edge>
  </edges>
</map>
"#;

fn write(dir: &Path, rel: &str, text: &str) -> PathBuf {
    let p = dir.join(rel);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn missing_sail_dir_names_the_path() {
    let dir = std::env::temp_dir().join(format!("sailnav-no-such-sail-{}", std::process::id()));
    let e = Sail::load(&dir).err().expect("loading from a missing directory fails").to_string();
    assert!(e.contains(&dir.join("maps").join("grid.xml").display().to_string()), "{e}");
    assert!(e.contains("SAIL_DIR"), "the message says how to point at the data: {e}");
}

#[test]
fn a_small_hand_written_map_loads() {
    let d = tmp("good");
    write(&d, "maps/grid.xml", GOOD_MAP);
    let m = load_map(&d, "grid").unwrap();
    assert_eq!((m.nodes.len(), m.edges.len()), (2, 1));
    assert!(m.edge_ahead(1, 1, sailnav::pose::Heading::East).is_some());
}

#[test]
fn malformed_xml_names_the_file() {
    let d = tmp("malformed");
    let p = write(&d, "maps/grid.xml", "<map><nodes><node x=\"1\" y=\"1\" item=\"\"></nodes></map>");
    let e = load_map(&d, "grid").unwrap_err().to_string();
    assert!(e.contains(&p.display().to_string()) && e.contains("not well-formed"), "{e}");
}

#[test]
fn unknown_floor_names_file_element_and_value() {
    let d = tmp("floor");
    let p = write(&d, "maps/grid.xml", &GOOD_MAP.replace("floor=\"wood\"", "floor=\"marble\""));
    let e = load_map(&d, "grid").unwrap_err().to_string();
    assert!(e.contains(&p.display().to_string()) && e.contains("<edge>") && e.contains("marble") && e.contains("line 8"), "{e}");
}

#[test]
fn unknown_item_names_file_element_and_value() {
    let d = tmp("item");
    let p = write(&d, "maps/grid.xml", &GOOD_MAP.replace("item=\"sofa\"", "item=\"piano\""));
    let e = load_map(&d, "grid").unwrap_err().to_string();
    assert!(e.contains(&p.display().to_string()) && e.contains("<node>") && e.contains("piano") && e.contains("line 4"), "{e}");
}

#[test]
fn other_map_defects_are_named() {
    let p = Path::new("maps/grid.xml");
    let cases = [
        (GOOD_MAP.replace(" wall=\"fish\"", ""), "missing attribute \"wall\""),
        (GOOD_MAP.replace("wall=\"fish\"", "wall=\"monet\""), "monet"),
        (GOOD_MAP.replace("node2=\"2,1\"", "node2=\"5,5\""), "(5,5) is not a node"),
        (GOOD_MAP.replace("x=\"2\"", "x=\"two\""), "\"two\" is not an integer"),
        (GOOD_MAP.replace("x=\"2\" y=\"1\"", "x=\"3\" y=\"1\"").replace("node2=\"2,1\"", "node2=\"3,1\""), "does not join grid neighbours"),
    ];
    for (xml, want) in cases {
        let e = parse_map(p, "grid", &xml).unwrap_err().to_string();
        assert!(e.contains("maps/grid.xml") && e.contains(want), "want {want:?} in {e}");
    }
}

fn instructions(path_field: &str) -> String {
    format!(r#"{{"examples": {{"example": [{{"_id": "Grid_X_1", "instruction": {{"__text": "go to the sofa"}}, "path": {path_field}}}]}}}}"#)
}

#[test]
fn malformed_instruction_files_name_the_file_and_example() {
    let p = Path::new("instructions/SingleSentence.grid.json");
    let cases = [
        ("{not json".to_string(), "not valid JSON"),
        (r#"{"examples": {}}"#.to_string(), "examples.example"),
        (r#"{"examples": {"example": [{"_id": "Grid_X_1", "instruction": "go"}]}}"#.to_string(), "example 0 (id Grid_X_1): missing path"),
        (instructions(r#""[(1, 1, 45)]""#), "not a multiple of 90"),
        (instructions(r#""(1, 1, 90)""#), "not a [...] list"),
    ];
    for (json, want) in cases {
        let e = parse_instructions(p, "grid", &json).unwrap_err().to_string();
        assert!(e.contains("SingleSentence.grid.json") && e.contains(want), "want {want:?} in {e}");
    }
}

#[test]
fn an_instruction_whose_path_leaves_the_map_is_refused_with_its_id_and_step() {
    let d = tmp("leaves");
    write(&d, "maps/grid.xml", GOOD_MAP);
    // (2,1) facing east has no hallway; (3,1) is not a node.
    write(&d, "instructions/SingleSentence.grid.json", &instructions(r#"{"__text": "[(1, 1, 90), (2, 1, 90), (3, 1, 90)]"}"#));
    let map = load_map(&d, "grid").unwrap();
    let ins = load_instructions(&d, "grid").unwrap();
    let e = Episode::from_instruction(&map, &ins[0]).unwrap_err().to_string();
    assert!(e.contains("Grid_X_1") && e.contains("step 1") && e.contains("(2, 1, 90)") && e.contains("(3, 1, 90)"), "{e}");
    // A start that is not a node.
    write(&d, "instructions/SingleSentence.grid.json", &instructions(r#""[(7, 7, 0)]""#));
    let ins = load_instructions(&d, "grid").unwrap();
    let e = Episode::from_instruction(&map, &ins[0]).unwrap_err().to_string();
    assert!(e.contains("Grid_X_1") && e.contains("(7, 7, 0)") && e.contains("not a node"), "{e}");
}

#[test]
fn a_route_that_leaves_the_map_is_refused_by_map_job() {
    let map = load_map(&sail_dir(None), "jelly").unwrap();
    let out = std::env::temp_dir().join(format!("sailnav-bad-{}-route.png", std::process::id()));
    let path = sailnav::sail::parse_path("[(18, 19, 90), (19, 19, 90), (20, 19, 90)]").unwrap();
    let e = sailnav::draw::map_job(&map, Some(path), &out).unwrap_err().to_string();
    assert!(e.contains("pose 2") && e.contains("(20, 19, 90)") && e.contains("jelly"), "{e}");
    assert!(!out.exists(), "no picture is written for a bad route");
    // A jump between nodes that no hallway joins.
    let path = sailnav::sail::parse_path("[(18, 19, 90), (18, 17, 90)]").unwrap();
    let e = sailnav::draw::map_job(&map, Some(path), &out).unwrap_err().to_string();
    assert!(e.contains("(18, 19, 90)") && e.contains("(18, 17, 90)") && e.contains("no hallway"), "{e}");
    // A good route is drawn.
    let path = sailnav::sail::parse_path("[(18, 19, 90), (19, 19, 90), (19, 19, 180)]").unwrap();
    sailnav::draw::map_job(&map, Some(path), &out).unwrap();
    let img = image::open(&out).unwrap().to_rgb8();
    assert!(img.width() > 300 && img.height() > 300);
    let _ = std::fs::remove_file(out);
}

fn cli(args: &[&str]) -> (i32, String) {
    let o = Command::new(env!("CARGO_BIN_EXE_runtime")).args(args).output().unwrap();
    (o.status.code().unwrap_or(-1), String::from_utf8_lossy(&o.stderr).into_owned())
}

#[test]
fn command_line_errors_are_clear_and_not_panics() {
    let out = std::env::temp_dir().join(format!("sailnav-bad-{}-cli", std::process::id()));
    let o = out.display().to_string();
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["render", "--map", "atlantis", "--out", &o], "unknown map \"atlantis\""),
        (vec!["map", "--map", "jelly", "--path", "[(99, 99, 0)]", "--out", &o], "(99, 99, 0) is not a node of map jelly"),
        (vec!["map", "--map", "jelly", "--path", "[(18, 19)]", "--out", &o], "--path"),
        (vec!["render", "--map", "jelly", "--out", &o, "--size", "0"], "--size"),
        (vec!["--sail", "/no/such/sail", "map", "--map", "grid", "--out", &o], "/no/such/sail/maps/grid.xml"),
    ];
    for (args, want) in cases {
        let (code, err) = cli(&args);
        assert_eq!(code, 1, "{args:?}: exit code {code}, stderr {err}");
        assert!(err.contains(want) && !err.contains("panicked"), "{args:?}: want {want:?} in {err}");
    }
    let _ = std::fs::remove_dir_all(&out);
}
