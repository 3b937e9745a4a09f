use certificate::ShieldConfig;
use sim_worker::planner::PlannerKind;
use sim_worker::world::{World, WorldConfig};
use std::sync::Arc;

#[test]
fn dbg() {
    let cfg = WorldConfig::default();
    let map = Arc::new(sim_worker::Map::hospital());
    for seed in 1..8 {
    let spec = sim_worker::EpisodeSpec::random(&map, seed, cfg.crowd.count, cfg.robot.radius).unwrap();
    let mut w = World::new(map.clone(), cfg.clone()).unwrap();
    w.set_shield(Some(ShieldConfig::default())).unwrap();
    w.reset(&spec).unwrap();
    let mut dwa = PlannerKind::Dwa.build_with(&cfg.planners);
    let mut shown = 0;
    let mut total = sim_worker::world::ShieldCounts::default();
    for step in 0..800 {
        let r = w.step_with(sim_worker::world::Driver::Planner(dwa.as_mut())).unwrap();
        total.add(&r.shield);
        if r.shield.changed() > 0 && shown < 3 {
            shown += 1;
            eprintln!("seed {seed} step {step} req ({:.3},{:.3}) cmd ({:.3},{:.3}) shield {:?} min_range {:.3} vel ({:.3},{:.3})", r.requested.v, r.requested.w, r.command.v, r.command.w, r.shield, r.min_range, w.robot.vel.v, w.robot.vel.w);
        }
        if r.outcome != sim_worker::Outcome::Running { eprintln!("seed {seed}: {:?} after {} steps, {:?}", r.outcome, step, total); break; }
    }
    }
}
