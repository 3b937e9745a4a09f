//! A hand-made corridor the planners drive through without a simulator: the
//! scene, its distance field, an A* path, a LiDAR scan cast from any pose,
//! and a closed loop (plan, then drive the command's arc for one period
//! under the acceleration limits). The crate's tests and its timing example
//! use it; the simulator is not involved.
//!
//! The corridor is 10 m × 2.4 m with a 0.6 m box on its centre line at x = 5:
//! the straight line runs into the box, and the passages beside it (0.9 m)
//! are wide enough for the 0.225 m footprint.

use crate::costmap::LocalCostmap;
use crate::geometry::{StaticScene, StaticShape, V2, v2};
use crate::grid::{Grid, PlanQuery};
use crate::kinematics::{LidarConfig, Pose2, RobotConfig, Twist};
use crate::{LocalPlanner, PlannerInput};
use std::time::{Duration, Instant};

/// The corridor, with what a robot in it knows.
pub struct Corridor {
    pub scene: StaticScene,
    pub grid: Grid,
    pub path: Vec<V2>,
    pub start: Pose2,
    pub goal: V2,
    pub robot: RobotConfig,
    pub lidar: LidarConfig,
    /// The control period (s): move_base's 20 Hz.
    pub period: f64,
}

/// How a closed loop through the corridor went.
#[derive(Debug, Clone)]
pub struct Drive {
    /// Control steps until the goal was within 0.3 m, if it was.
    pub reached: Option<usize>,
    /// The least distance from the footprint's centre to a surface (m).
    pub min_clearance: f64,
    /// Steps the planner said it found no valid command.
    pub invalid: usize,
    /// Each `plan` call's time.
    pub plan_times: Vec<Duration>,
}

impl Default for Corridor {
    fn default() -> Self {
        Self::new()
    }
}

impl Corridor {
    pub fn new() -> Corridor {
        let (len, width, t) = (10.0, 2.4, 0.1);
        let shapes = vec![
            StaticShape::rect(v2(len / 2.0, -t / 2.0), v2(len / 2.0 + t, t / 2.0), 0.0),
            StaticShape::rect(
                v2(len / 2.0, width + t / 2.0),
                v2(len / 2.0 + t, t / 2.0),
                0.0,
            ),
            StaticShape::rect(v2(-t / 2.0, width / 2.0), v2(t / 2.0, width / 2.0), 0.0),
            StaticShape::rect(
                v2(len + t / 2.0, width / 2.0),
                v2(t / 2.0, width / 2.0),
                0.0,
            ),
            StaticShape::rect(v2(5.0, width / 2.0), v2(0.3, 0.3), 0.0),
        ];
        let (min, max) = (v2(-t, -t), v2(len + t, width + t));
        let scene = StaticScene::new(shapes, min, max);
        let grid = Grid::rasterize(&scene, min, max, 0.05);
        let robot = RobotConfig::default();
        let start = Pose2::new(1.0, width / 2.0, 0.0);
        let goal = v2(9.0, width / 2.0);
        let query = PlanQuery {
            clearance: robot.radius,
            inflation_radius: 0.55,
            cost_scaling: 10.0,
            cost_weight: 1.0,
            escape_radius: 0.6,
        };
        let path = grid
            .astar(start.pos(), goal, &query, None)
            .expect("the corridor has a path round the box");
        Corridor {
            scene,
            grid,
            path,
            start,
            goal,
            robot,
            lidar: LidarConfig::default(),
            period: 0.05,
        }
    }

    /// The scan from `pose` (no noise; no return reads `max_range`).
    pub fn scan(&self, pose: &Pose2) -> Vec<f32> {
        (0..self.lidar.beams)
            .map(|i| {
                let a = pose.theta + self.lidar.beam_angle(i);
                self.scene
                    .cast_ray(pose.pos(), v2(a.cos(), a.sin()), self.lidar.max_range)
                    as f32
            })
            .collect()
    }

    /// The part of the path from the point nearest `p` on.
    pub fn path_from(&self, p: V2) -> &[V2] {
        let nearest = (0..self.path.len())
            .min_by(|&a, &b| {
                (self.path[a] - p)
                    .length()
                    .total_cmp(&(self.path[b] - p).length())
            })
            .unwrap_or(0);
        &self.path[nearest..]
    }

    /// Drive `planner` from the start for at most `steps` control periods.
    pub fn drive(&self, planner: &mut dyn LocalPlanner, steps: usize) -> Drive {
        planner.reset();
        let (mut pose, mut vel) = (self.start, Twist::ZERO);
        let mut out = Drive {
            reached: None,
            min_clearance: f64::INFINITY,
            invalid: 0,
            plan_times: Vec::with_capacity(steps),
        };
        for step in 0..steps {
            if (pose.pos() - self.goal).length() < 0.3 {
                out.reached = Some(step);
                break;
            }
            let costmap = LocalCostmap::from_scan(&self.lidar, &self.scan(&pose), &pose);
            let input = PlannerInput {
                pose,
                vel,
                costmap: &costmap,
                static_map: &self.grid,
                scene: &self.scene,
                path: self.path_from(pose.pos()),
                goal: self.goal,
                robot: &self.robot,
                control_period: self.period,
            };
            let t = Instant::now();
            let plan = planner.plan(&input);
            out.plan_times.push(t.elapsed());
            if !plan.ok {
                out.invalid += 1;
            }
            (pose, vel) = self.advance(pose, vel, plan.cmd);
            if let Some((d, _)) = self.scene.nearest(pose.pos(), 2.0) {
                out.min_clearance = out.min_clearance.min(d);
            }
        }
        out
    }

    /// One control period: the base's hold ([`RobotConfig::drive`]) in
    /// 5 ms steps.
    fn advance(&self, mut pose: Pose2, mut vel: Twist, cmd: Twist) -> (Pose2, Twist) {
        let n = 10;
        for _ in 0..n {
            self.robot
                .drive(&mut pose, &mut vel, cmd, self.period / n as f64);
        }
        (pose, vel)
    }
}
