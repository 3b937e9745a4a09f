//! Episode specifications: the study's named scenarios and the seeded random
//! start/goal sampler (about 30 m apart, across rooms).

use crate::map::{Map, PedKind};
use crate::robot::Pose2;
use planners::geometry::{V2, v2};
use planners::grid::PlanQuery;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A pedestrian with a scripted walk (scenarios).
#[derive(Debug, Clone)]
pub struct ScriptedPed {
    pub start: V2,
    pub goal: V2,
    pub kind: PedKind,
    pub speed: Option<f64>,
    pub delay: f64,
}

#[derive(Debug, Clone)]
pub enum Crowd {
    /// `count` pedestrians walking between the map's pedestrian goals.
    Random {
        count: usize,
    },
    Scripted(Vec<ScriptedPed>),
}

#[derive(Debug, Clone)]
pub struct EpisodeSpec {
    pub name: String,
    pub seed: u64,
    pub start: Pose2,
    pub goal: V2,
    pub crowd: Crowd,
    pub max_steps: Option<usize>,
}

#[derive(Debug, thiserror::Error)]
pub enum ScenarioError {
    #[error("unknown scenario {name:?}; the map has: {known}")]
    Unknown { name: String, known: String },
    #[error(
        "no start/goal pair {min:.0}-{max:.0} m apart with a path found in {tries} tries on map {map}"
    )]
    NoPair {
        map: String,
        min: f64,
        max: f64,
        tries: usize,
    },
}

impl EpisodeSpec {
    /// A named scenario of the map, with its scripted pedestrians.
    pub fn scenario(map: &Map, name: &str, seed: u64) -> Result<EpisodeSpec, ScenarioError> {
        let s = map.scenario(name).ok_or_else(|| ScenarioError::Unknown {
            name: name.into(),
            known: map
                .scenarios
                .iter()
                .map(|s| s.name.as_str())
                .collect::<Vec<_>>()
                .join(", "),
        })?;
        Ok(EpisodeSpec {
            name: s.name.clone(),
            seed,
            start: Pose2::new(s.start[0], s.start[1], s.start[2].to_radians()),
            goal: v2(s.goal[0], s.goal[1]),
            crowd: Crowd::Scripted(
                s.pedestrian
                    .iter()
                    .map(|p| ScriptedPed {
                        start: v2(p.start[0], p.start[1]),
                        goal: v2(p.goal[0], p.goal[1]),
                        kind: p.kind,
                        speed: p.speed,
                        delay: p.delay,
                    })
                    .collect(),
            ),
            max_steps: s.max_steps,
        })
    }

    /// A random episode: start and goal in different rooms (or anywhere free on
    /// maps without rooms), joined by a global path 25–35 m long (the paper's
    /// "two locations about 30 m apart, traversing rooms").
    pub fn random(
        map: &Map,
        seed: u64,
        pedestrians: usize,
        clearance: f64,
    ) -> Result<EpisodeSpec, ScenarioError> {
        let (min_dist, max_dist) = (25.0, 35.0);
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x7e7e_5eed_0000_0001);
        let q = PlanQuery::clearance(clearance);
        let tries = 40;
        let cost = map.cost_field(&q);
        for _ in 0..tries {
            let Some(s) = sample_point(map, &mut rng, 0.5) else {
                continue;
            };
            // One flood from the start gives every goal's path length.
            let geo = map.plan.geodesic_from(&cost, s);
            for _ in 0..200 {
                let Some(g) = sample_point(map, &mut rng, 0.5) else {
                    continue;
                };
                if !map.rooms.is_empty() && map.room_of(s) == map.room_of(g) {
                    continue;
                }
                let Some((gx, gy)) = map.plan.cell_of(g) else {
                    continue;
                };
                let len = geo[gy * map.plan.width + gx];
                if !(min_dist..=max_dist).contains(&len) {
                    continue;
                }
                let heading = rng.random_range(-std::f64::consts::PI..std::f64::consts::PI);
                return Ok(EpisodeSpec {
                    name: format!("random-{seed}"),
                    seed,
                    start: Pose2::new(s.x, s.y, heading),
                    goal: g,
                    crowd: Crowd::Random { count: pedestrians },
                    max_steps: None,
                });
            }
        }
        Err(ScenarioError::NoPair {
            map: map.name.clone(),
            min: min_dist,
            max: max_dist,
            tries,
        })
    }
}

/// A free point at least `clearance` from obstacles, inside a room when the map has rooms.
fn sample_point(map: &Map, rng: &mut ChaCha8Rng, clearance: f64) -> Option<V2> {
    for _ in 0..50 {
        let p = if map.rooms.is_empty() {
            v2(
                rng.random_range(map.min.x..map.max.x),
                rng.random_range(map.min.y..map.max.y),
            )
        } else {
            let r = &map.rooms[rng.random_range(0..map.rooms.len())];
            v2(
                rng.random_range(r.min.x..r.max.x),
                rng.random_range(r.min.y..r.max.y),
            )
        };
        if map.fine.distance_at(p) >= clearance {
            return Some(p);
        }
    }
    None
}
