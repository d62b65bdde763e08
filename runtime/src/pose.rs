//! Where the robot stands and which way it faces: the ground floor that the maps (`sail`) and
//! the rules of moving (`world`) share.
//!
//! Headings are degrees on the wire and in the SAIL files (0, 90, 180, 270: 0 faces −y, 90 +x,
//! 180 +y, 270 −x; (0,0) is upper left). Inside the runtime a heading is a `Heading`, so a bad
//! one is refused where it is read, never found later.

use std::fmt;

use serde::{Deserialize, Serialize};

/// One of the four grid directions, in the order of the model's one-hot input. North is −y (up
/// on the drawn map), east +x.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(try_from = "u16", into = "u16")]
pub enum Heading {
    North,
    East,
    South,
    West,
}

/// A heading that is not 0, 90, 180 or 270 degrees.
#[derive(Clone, Copy, Debug, PartialEq, Eq, thiserror::Error)]
#[error("heading {0} is not 0, 90, 180 or 270")]
pub struct BadHeading(pub u16);

impl Heading {
    /// In the order of the model's one-hot input: 0, 90, 180, 270 degrees.
    pub const ALL: [Heading; 4] = [Heading::North, Heading::East, Heading::South, Heading::West];

    pub fn from_degrees(degrees: u16) -> Result<Heading, BadHeading> {
        match degrees {
            0 => Ok(Heading::North),
            90 => Ok(Heading::East),
            180 => Ok(Heading::South),
            270 => Ok(Heading::West),
            d => Err(BadHeading(d)),
        }
    }

    /// The heading nearest to `degrees` (any angle; halfway rounds away from 0).
    pub fn nearest(degrees: f32) -> Heading {
        let quarters = (degrees / 90.0).round() as i64;
        Heading::ALL[quarters.rem_euclid(4) as usize]
    }

    pub fn degrees(self) -> u16 {
        self as u16 * 90
    }

    /// Index in `ALL` (the model's one-hot input).
    pub fn index(self) -> usize {
        self as usize
    }

    /// A quarter turn counter-clockwise (the LEFT action).
    pub fn left(self) -> Heading {
        Heading::ALL[(self.index() + 3) % 4]
    }

    /// A quarter turn clockwise (the RIGHT action).
    pub fn right(self) -> Heading {
        Heading::ALL[(self.index() + 1) % 4]
    }

    pub fn back(self) -> Heading {
        Heading::ALL[(self.index() + 2) % 4]
    }

    /// How many quarter turns clockwise (RIGHT) lead from `self` to `to`: 0 to 3.
    pub fn right_turns_to(self, to: Heading) -> usize {
        (to.index() + 4 - self.index()) % 4
    }

    /// Unit step on the grid: (dx, dy).
    pub fn delta(self) -> (i32, i32) {
        match self {
            Heading::North => (0, -1),
            Heading::East => (1, 0),
            Heading::South => (0, 1),
            Heading::West => (-1, 0),
        }
    }

    /// The absolute directions of the four views, in observation order: FRONT, LEFT, BACK, RIGHT.
    pub fn views(self) -> [Heading; 4] {
        [self, self.left(), self.back(), self.right()]
    }
}

impl TryFrom<u16> for Heading {
    type Error = BadHeading;
    fn try_from(degrees: u16) -> Result<Heading, BadHeading> {
        Heading::from_degrees(degrees)
    }
}

impl From<Heading> for u16 {
    fn from(h: Heading) -> u16 {
        h.degrees()
    }
}

/// Degrees, as files and logs write it.
impl fmt::Display for Heading {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}", self.degrees())
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct Pose {
    pub x: i32,
    pub y: i32,
    pub heading: Heading,
}

impl Pose {
    pub fn new(x: i32, y: i32, heading: Heading) -> Pose {
        Pose { x, y, heading }
    }

    pub fn same_position(self, other: Pose) -> bool {
        self.x == other.x && self.y == other.y
    }

    /// One step ahead on the grid, whatever the map.
    pub fn ahead(self) -> Pose {
        let (dx, dy) = self.heading.delta();
        Pose { x: self.x + dx, y: self.y + dy, ..self }
    }

    pub fn turned_left(self) -> Pose {
        Pose { heading: self.heading.left(), ..self }
    }

    pub fn turned_right(self) -> Pose {
        Pose { heading: self.heading.right(), ..self }
    }
}

impl fmt::Display for Pose {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "({}, {}, {})", self.x, self.y, self.heading)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn degrees_round_trip_and_others_are_refused() {
        for h in Heading::ALL {
            assert_eq!(Heading::from_degrees(h.degrees()), Ok(h));
        }
        assert_eq!(Heading::ALL.map(Heading::degrees), [0, 90, 180, 270]);
        for d in [45, 360, 450, 1, 65535] {
            assert_eq!(Heading::from_degrees(d), Err(BadHeading(d)));
        }
        assert_eq!(BadHeading(45).to_string(), "heading 45 is not 0, 90, 180 or 270");
    }

    #[test]
    fn turns_and_views() {
        assert_eq!(Heading::North.left(), Heading::West);
        assert_eq!(Heading::West.right(), Heading::North);
        assert_eq!(Heading::East.back(), Heading::West);
        assert_eq!(Heading::East.views().map(Heading::degrees), [90, 0, 270, 180]);
        for h in Heading::ALL {
            assert_eq!(h.left().right(), h);
            assert_eq!(h.right_turns_to(h.right()), 1);
            assert_eq!(h.right_turns_to(h.back()), 2);
            assert_eq!(h.right_turns_to(h.left()), 3);
            assert_eq!(h.right_turns_to(h), 0);
        }
    }

    #[test]
    fn nearest_snaps_any_angle() {
        assert_eq!(Heading::nearest(44.0), Heading::North);
        assert_eq!(Heading::nearest(46.0), Heading::East);
        assert_eq!(Heading::nearest(-90.0), Heading::West);
        assert_eq!(Heading::nearest(355.0), Heading::North);
        assert_eq!(Heading::nearest(540.0), Heading::South);
    }

    #[test]
    fn serialises_as_degrees() {
        let p = Pose::new(3, -4, Heading::West);
        let json = serde_json::to_string(&p).unwrap();
        assert_eq!(json, r#"{"x":3,"y":-4,"heading":270}"#);
        assert_eq!(serde_json::from_str::<Pose>(&json).unwrap(), p);
        assert!(serde_json::from_str::<Pose>(r#"{"x":3,"y":-4,"heading":45}"#).unwrap_err().to_string().contains("heading 45"));
        assert_eq!(p.to_string(), "(3, -4, 270)");
    }
}
