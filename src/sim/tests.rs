//! Simulator tests: scene compilation, split disjointness, state round trip, one expert episode per task.

use super::kitchen::{self, split_styles};
use super::*;
use mujoco_rs::prelude::MjModel;
use std::collections::HashSet;

#[test]
fn mjcf_compiles_for_several_seeds_and_both_splits() {
    for split in [Split::Train, Split::Eval] {
        for seed in [0u64, 1, 7, 123, 9999] {
            let k = kitchen::generate(seed, split);
            assert!(k.mjcf.contains(r#"shadowsize="0""#) && k.mjcf.contains(r#"offsamples="0""#));
            assert!(k.mjcf.contains(r#"timestep="0.002""#));
            let m = MjModel::from_xml_string(&k.mjcf).unwrap_or_else(|e| panic!("seed {seed} {split}: {e}"));
            for cam in ["left_agentview", "right_agentview", "eye_in_hand"] {
                assert!(m.name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_CAMERA, cam).is_some(), "{cam}");
            }
            assert!(m.name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_BODY, "robot0_base").is_some());
            assert!(m.name_to_id(mujoco_rs::prelude::MjtObjBase::mjOBJ_SITE, "robot0_eef").is_some());
        }
    }
}

#[test]
fn generation_is_deterministic() {
    assert_eq!(kitchen::generate(42, Split::Train).mjcf, kitchen::generate(42, Split::Train).mjcf);
    assert_ne!(kitchen::generate(42, Split::Train).mjcf, kitchen::generate(43, Split::Train).mjcf);
}

#[test]
fn train_and_eval_are_disjoint() {
    let (ts, es): (HashSet<u32>, HashSet<u32>) =
        (split_styles(Split::Train).into_iter().collect(), split_styles(Split::Eval).into_iter().collect());
    assert!(ts.is_disjoint(&es) && !ts.is_empty() && !es.is_empty());
    let collect = |split: Split| {
        let mut styles = HashSet::new();
        let mut schemes = HashSet::new();
        let mut inst = HashSet::new();
        let mut cats = HashSet::new();
        for seed in 0..300u64 {
            let k = kitchen::generate(seed, split);
            styles.insert(k.layout.style);
            // The scheme index is per split; record the colours it produced.
            schemes.insert(format!("{}:{}", split, k.layout.scheme));
            for o in k.layout.objects.iter().chain(std::iter::once(&k.layout.mug)) {
                inst.insert(o.instance_key());
                cats.insert(o.category);
            }
        }
        (styles, inst, cats)
    };
    let (st, it, ct) = collect(Split::Train);
    let (se, ie, _) = collect(Split::Eval);
    assert!(st.is_disjoint(&se), "layout styles overlap");
    assert!(it.is_disjoint(&ie), "object instances overlap");
    assert!(st.len() > 10 && se.len() > 3, "too few styles: {} {}", st.len(), se.len());
    assert!(ct.len() >= 15, "only {} categories seen", ct.len());
    // Colours of cabinets/counters differ too (disjoint scheme palettes).
    let colours = |split: Split| -> HashSet<String> { (0..50u64).map(|s| carcass_rgba(&kitchen::generate(s, split).mjcf)).collect() };
    assert!(colours(Split::Train).is_disjoint(&colours(Split::Eval)));
}

/// The counter carcass's colour in a kitchen's MJCF (the cabinet colour of its scheme).
fn carcass_rgba(mjcf: &str) -> String {
    let i = mjcf.find("name=\"counter_carcass\"").unwrap();
    let j = mjcf[i..].find("rgba=\"").unwrap() + i + 6;
    mjcf[j..j + 17].to_string()
}

#[test]
fn another_appearance_keeps_the_layout_and_changes_only_the_colours_and_sizes() {
    let train_colours: HashSet<String> = (0..50u64).map(|s| carcass_rgba(&kitchen::generate(s, Split::Train).mjcf)).collect();
    for seed in [0u64, 3, 17, 1_000_000, 1_000_001] {
        let own = kitchen::generate(seed, Split::Eval);
        let mixed = kitchen::generate_with_appearance(seed, Split::Eval, Split::Train);
        assert_eq!(kitchen::generate_with_appearance(seed, Split::Eval, Split::Eval).mjcf, own.mjcf, "seed {seed}");
        assert_eq!((mixed.layout.style, mixed.layout.slots), (own.layout.style, own.layout.slots), "seed {seed}: the layout moved");
        let sides = |k: &kitchen::Kitchen| k.layout.drawers.iter().map(|d| (d.joint.clone(), d.side_name)).collect::<Vec<_>>();
        assert_eq!(sides(&mixed), sides(&own), "seed {seed}");
        assert!(split_styles(Split::Eval).contains(&mixed.layout.style));
        assert!(train_colours.contains(&carcass_rgba(&mixed.mjcf)), "seed {seed}: {} is not a training colour", carcass_rgba(&mixed.mjcf));
        assert!(!train_colours.contains(&carcass_rgba(&own.mjcf)), "seed {seed}");
        // Training sizes are 0.90-0.99, eval ones 1.01-1.08.
        for o in mixed.layout.objects.iter().chain(std::iter::once(&mixed.layout.mug)) {
            assert!(o.scale < 1.0, "seed {seed}: {} has an eval size", o.instance_key());
        }
        assert!(own.layout.objects.iter().all(|o| o.scale > 1.0), "seed {seed}");
        MjModel::from_xml_string(&mixed.mjcf).unwrap_or_else(|e| panic!("seed {seed}: {e}"));
    }
}

#[test]
fn the_counter_front_crop_holds_the_drawers_and_the_hand_but_not_the_fixtures_behind() {
    use super::pointcloud::COUNTER_FRONT;
    let base = |p: [f64; 3]| {
        let b = spec::ROBOT_BASE_POS;
        [(p[0] - b[0]) as f32, (p[1] - b[1]) as f32, (p[2] - b[2]) as f32]
    };
    for split in [Split::Train, Split::Eval] {
        for seed in [0u64, 1, 2, 5, 11, 1_000_000, 1_000_003] {
            for task in ["OpenDrawer", "CloseDrawer"] {
                let env = Env::new(task, seed, split).unwrap();
                for d in &env.layout().drawers {
                    let h = env.site_pos(&d.handle_site);
                    assert!(COUNTER_FRONT.contains(base(h)), "{task} seed {seed} {split}: the {} drawer's handle at {h:?}", d.side_name);
                }
                let (eef, _) = env.eef_pose();
                assert!(COUNTER_FRONT.contains(base(eef)), "{task} seed {seed} {split}: the hand at {eef:?}");
                // The microwave's chamber and the coffee machine's button stay out; the microwave
                // door's handle bar (world y 0.205) is the one part of a fixture behind the front
                // that reaches into the crop.
                let chamber = env.layout().microwave.interior.center();
                for (what, p) in [("the microwave chamber", chamber), ("the coffee button", env.site_pos("coffee_button_btn"))] {
                    assert!(!COUNTER_FRONT.contains(base(p)), "{task} seed {seed} {split}: {what} at {p:?} is inside");
                }
                assert!(COUNTER_FRONT.contains(base(env.site_pos("microwave_door_handle"))));
            }
        }
    }
}

#[test]
fn unknown_task_and_split_errors_are_helpful() {
    let e = Env::new("MakeTea", 0, Split::Train).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(e.contains("MakeTea") && e.contains("OpenDrawer") && e.contains("CoffeeServeMug"), "{e}");
    let e = "test".parse::<Split>().unwrap_err().to_string();
    assert!(e.contains("train") && e.contains("eval") && e.contains("test"), "{e}");
}

#[test]
fn state_round_trip_restores_the_scene() {
    let mut env = Env::new("OpenDrawer", 3, Split::Train).unwrap();
    let s0 = env.state();
    let p0 = env.proprio();
    for _ in 0..5 {
        env.step(&[0.5, 0.0, -0.2, 0.0, 0.0, 0.1, 1.0]);
    }
    assert_ne!(env.proprio().eef_pos, p0.eef_pos);
    env.set_state(&s0).unwrap();
    let p1 = env.proprio();
    for i in 0..3 {
        assert!((p1.eef_pos[i] - p0.eef_pos[i]).abs() < 1e-9);
    }
    assert!(env.set_state(&s0[1..]).is_err());
}

#[test]
fn actions_are_bounded_and_nan_safe() {
    let mut env = Env::new("OpenDrawer", 1, Split::Train).unwrap();
    let p0 = env.proprio().eef_pos;
    env.step(&[f32::NAN, 100.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
    let p1 = env.proprio().eef_pos;
    assert!(p1.iter().all(|v| v.is_finite()));
    // A clipped +1 in y moves at most MAX_DPOS (plus a little servo overshoot).
    assert!((p1[1] - p0[1]).abs() < robot::MAX_DPOS + 0.01, "{p0:?} -> {p1:?}");
    assert!((p1[0] - p0[0]).abs() < 0.01);
}

/// Tasks whose expert is expected to succeed on the seed below (all 24 at the time of writing;
/// see the report for measured rates).
const MUST_PASS: [&str; 24] = [
    "PnPCounterToCab",
    "PnPCabToCounter",
    "PnPCounterToSink",
    "PnPSinkToCounter",
    "PnPCounterToMicrowave",
    "PnPMicrowaveToCounter",
    "PnPStoveToCounter",
    "PnPCounterToStove",
    "OpenSingleDoor",
    "CloseSingleDoor",
    "OpenDoubleDoor",
    "CloseDoubleDoor",
    "OpenDrawer",
    "CloseDrawer",
    "TurnOnStove",
    "TurnOffStove",
    "TurnOnSinkFaucet",
    "TurnOffSinkFaucet",
    "TurnSinkSpout",
    "CoffeePressButton",
    "TurnOnMicrowave",
    "TurnOffMicrowave",
    "CoffeeSetupMug",
    "CoffeeServeMug",
];

fn expert_succeeds(task: &str, seed: u64, split: Split) {
    let o = run_expert_episode(task, seed, split).unwrap();
    assert!(o.success, "{task} seed {seed} {split}: expert failed after {} steps", o.steps);
    assert!(o.steps <= task_by_name(task).unwrap().horizon);
}

#[test]
fn expert_episode_succeeds_for_every_task() {
    let mut failed = Vec::new();
    for t in MUST_PASS {
        let r = std::panic::catch_unwind(|| expert_succeeds(t, 2, Split::Train));
        if r.is_err() {
            failed.push(t);
        }
    }
    assert!(failed.is_empty(), "experts failed: {failed:?}");
}

#[test]
fn expert_episode_succeeds_on_eval_kitchens() {
    for t in ["OpenDrawer", "PnPCounterToSink", "TurnOnStove", "CoffeeSetupMug"] {
        expert_succeeds(t, 5, Split::Eval);
    }
}

#[test]
fn success_is_not_trivially_true_at_reset() {
    for t in all_tasks() {
        let env = Env::new(t.name, 11, Split::Train).unwrap();
        assert!(!env.check_success(), "{} is already successful at reset", t.name);
        assert!(!env.instruction().is_empty());
    }
}

#[test]
fn expert_plan_is_what_the_expert_then_does_and_leaves_the_episode_as_it_was() {
    // Looking ahead from a perturbed state gives the noise-free expert's next actions exactly
    // (its hidden stage included), and neither the scene, the step count nor the expert moves.
    let mut env = Env::new("OpenDrawer", 3, Split::Train).unwrap();
    let mut expert = Expert::new(&env, 3).with_noise(0.0).with_gain(0.3).with_max_action(0.4);
    for _ in 0..12 {
        let a = expert.actions(&env).clean;
        env.step(&[a[0] + 0.2, a[1] - 0.1, a[2], a[3], a[4], a[5], a[6]]);
    }
    let (s0, t0) = (env.state(), env.t());
    let plan = expert.plan(&mut env, 10).unwrap();
    assert_eq!((env.state(), env.t()), (s0, t0), "the look-ahead restores the episode");
    assert_eq!(plan.len(), 10);
    for (k, want) in plan.iter().enumerate() {
        let a = expert.actions(&env).clean;
        assert_eq!(&a, want, "planned action {k}");
        env.step(&a);
    }
    assert_ne!(plan[0], plan[9], "the plan moves the hand (a constant plan would pass trivially)");
    // Past the episode's end the last action repeats.
    let mut env = Env::new("OpenDrawer", 3, Split::Train).unwrap();
    let expert = Expert::new(&env, 3).with_noise(0.0).with_gain(0.3).with_max_action(0.4);
    let horizon = env.spec().horizon;
    let long = expert.plan(&mut env, horizon + 5).unwrap();
    assert_eq!(env.t(), 0);
    assert!(long[horizon..].iter().all(|a| *a == long[horizon - 1]), "repeats after the horizon");
}

#[test]
fn catch_up_skips_a_waypoint_the_hand_has_passed() {
    // Drive the expert past the waypoint above the handle and a few steps down towards it. A
    // fresh expert built now starts at that waypoint stage and sends the hand back up; with
    // catch-up it sees the hand on its own path down and continues down, in the next stage.
    let mut env = Env::new("OpenDrawer", 3, Split::Train).unwrap();
    let mut expert = Expert::new(&env, 3).with_noise(0.0).with_gain(0.3).with_max_action(0.4);
    let mut descending = 0;
    for _ in 0..300 {
        let a = expert.actions(&env).clean;
        if expert.progress().0 == 1 {
            descending += 1;
            if descending == 4 {
                break;
            }
        }
        env.step(&a);
    }
    assert_eq!(expert.progress().0, 1, "the expert reached its second stage (down to the handle)");
    let follow = expert.actions(&env).clean;
    let mut fresh = Expert::new(&env, 3).with_noise(0.0).with_gain(0.3).with_max_action(0.4);
    let back_up = fresh.actions(&env).clean;
    assert_eq!(fresh.progress().0, 0);
    assert!(back_up[2] > 0.0 && follow[2] < 0.0, "without catch-up up ({}), the expert itself down ({})", back_up[2], follow[2]);
    let mut caught = Expert::new(&env, 3).with_noise(0.0).with_gain(0.3).with_max_action(0.4).with_catch_up(true);
    let a = caught.actions(&env).clean;
    assert_eq!(caught.progress().0, 1, "catch-up skips the waypoint");
    assert_eq!(a, follow, "and continues as the expert that passed it");
    // At the start of the episode the hand is far from that path: catch-up changes nothing.
    let env0 = Env::new("OpenDrawer", 3, Split::Train).unwrap();
    let (mut plain, mut with) = (Expert::new(&env0, 3).with_noise(0.0), Expert::new(&env0, 3).with_noise(0.0).with_catch_up(true));
    assert_eq!(plain.actions(&env0), with.actions(&env0));
    assert_eq!(with.progress().0, 0);
}

#[test]
fn dart_records_the_clean_command_and_executes_the_noisy_one() {
    // Two experts on the same scene: one noisy, one noise-free. On every state the noisy one
    // reaches, its clean command equals the noise-free expert's command for that state, and its
    // executed command differs from it by the noise only (gripper untouched).
    let mut env = Env::new("OpenDrawer", 3, Split::Train).unwrap();
    let mut noisy = Expert::new(&env, 3).with_noise(0.2);
    let mut clean_twin = Expert::new(&env, 3).with_noise(0.0);
    let mut max_diff = 0f32;
    for _ in 0..20 {
        let a = noisy.actions(&env);
        let b = clean_twin.actions(&env);
        assert_eq!(a.clean, b.clean, "t={}", env.t());
        assert_eq!(b.clean, b.executed, "a noise-free expert executes its clean command");
        assert_eq!(a.clean[6], a.executed[6], "the gripper command carries no noise");
        max_diff = max_diff.max(a.clean.iter().zip(&a.executed).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max));
        if env.step(&a.executed).done {
            break;
        }
    }
    assert!(max_diff > 0.05, "noise of std 0.2 must show in the executed commands (max diff {max_diff})");
}

#[test]
fn expert_gain_and_cap_shape_the_command() {
    let env = Env::new("OpenDrawer", 3, Split::Train).unwrap();
    let fast = Expert::new(&env, 3).with_noise(0.0).actions(&env).clean;
    let slow = Expert::new(&env, 3).with_noise(0.0).with_gain(0.3).with_max_action(0.4).actions(&env).clean;
    assert!(slow[..6].iter().all(|x| x.abs() <= 0.4 + 1e-6), "{slow:?}");
    assert!(fast[..3].iter().any(|x| x.abs() > 0.4), "the first reach is fast by default: {fast:?}");
    assert_eq!(fast[6], slow[6]);
}

#[test]
fn funnel_approach_keeps_the_hand_above_the_handle_until_over_it_and_succeeds() {
    use super::expert::{Approach, FUNNEL_SLOPE};
    for task in ["OpenDrawer", "CloseDrawer"] {
        for seed in 0..3u64 {
            let mut env = Env::new(task, seed, Split::Train).unwrap();
            let handle = env.layout().drawers[env.episode().part].handle_site.clone();
            let mut expert = Expert::new(&env, seed).with_noise(0.0).with_gain(0.3).with_max_action(0.4).with_approach(&env, Approach::Funnel);
            let (mut success, mut closed) = (false, false);
            for _ in 0..400 {
                let a = expert.actions(&env);
                closed |= a.clean[6] > 0.0;
                if !closed {
                    // Before the grasp, a hand beside the handle is never lower than the funnel
                    // allows (minus what one capped step and the 6 mm tolerance can take).
                    let (h, p) = (env.eef_pose().0, env.site_pos(&handle));
                    let xy = ((h[0] - p[0]).powi(2) + (h[1] - p[1]).powi(2)).sqrt();
                    if xy > 0.03 {
                        let floor = p[2] + (FUNNEL_SLOPE * xy).min(0.07) - 0.03;
                        assert!(h[2] >= floor, "{task} seed {seed} t={}: hand z {:.3} below {floor:.3} at {xy:.3} m beside the handle", env.t(), h[2]);
                    }
                }
                let r = env.step(&a.executed);
                if r.done {
                    success = r.success;
                    break;
                }
            }
            assert!(success, "{task} seed {seed}: the funnel expert failed");
        }
    }
}

#[test]
fn part_shift_names_another_part_of_the_same_kitchen_and_the_expert_still_succeeds() {
    let run = |env: &mut Env, seed: u64| {
        let mut ex = Expert::new(env, seed);
        loop {
            let a = ex.action(env);
            if env.step(&a).done {
                return env.check_success();
            }
        }
    };
    for (task, parts) in [("OpenDrawer", 2), ("CloseDrawer", 2), ("TurnOnStove", 4), ("TurnSinkSpout", 2)] {
        let base = Env::new(task, 4, Split::Train).unwrap();
        let mut seen = HashSet::from([base.instruction().to_string()]);
        for shift in 1..parts {
            let mut env = Env::new_shifted(task, 4, Split::Train, shift).unwrap();
            assert_eq!(env.mjcf(), base.mjcf(), "{task} shift {shift}: the kitchen changed");
            assert!(seen.insert(env.instruction().to_string()), "{task} shift {shift}: {:?} was already named", env.instruction());
            assert!(run(&mut env, 4), "{task} shift {shift} ({}): the expert failed", env.instruction());
        }
        // A full turn is the unshifted episode; tasks without named parts ignore the shift.
        assert_eq!(Env::new_shifted(task, 4, Split::Train, parts).unwrap().instruction(), base.instruction());
    }
    let e = Env::new_shifted("CoffeePressButton", 4, Split::Train, 1).unwrap();
    assert_eq!(e.instruction(), Env::new("CoffeePressButton", 4, Split::Train).unwrap().instruction());
}

#[test]
fn push_closes_the_drawer_with_the_closed_hand_and_never_grasps() {
    use super::expert::Approach;
    // The demos' style (gain 0.3, capped at 0.4, the default noise) on both splits, both drawers.
    let mut sides = HashSet::new();
    for (seed, split) in [(0u64, Split::Train), (1, Split::Train), (2, Split::Train), (3, Split::Train), (5, Split::Eval), (6, Split::Eval)] {
        let mut env = Env::new("CloseDrawer", seed, split).unwrap();
        sides.insert(env.instruction().to_string());
        let handle = env.layout().drawers[env.episode().part].handle_site.clone();
        let mut ex = Expert::new(&env, seed).with_gain(0.3).with_max_action(0.4).with_approach(&env, Approach::Push);
        let mut behind = f64::NEG_INFINITY;
        let success = loop {
            let a = ex.actions(&env);
            assert_eq!(a.clean[6], 1.0, "seed {seed} t={}: the hand stays closed", env.t());
            let (h, p) = (env.eef_pose().0, env.site_pos(&handle));
            if ex.progress().0 >= 2 {
                // Pushing (the hand starts over the counter, behind every handle).
                behind = behind.max(h[1] - p[1]);
            }
            let r = env.step(&a.executed);
            if r.done {
                break r.success;
            }
        };
        assert!(success, "CloseDrawer seed {seed} {split} ({}): the pushing expert failed at t={}", env.instruction(), env.t());
        // It pushed: the hand's centre stayed in front of the bar (a grasp puts it on the bar).
        assert!(behind < -0.01, "seed {seed}: the hand's centre came within {behind:.3} m of the bar's line");
    }
    assert_eq!(sides.len(), 2, "both drawers were asked for: {sides:?}");
    // OpenDrawer cannot be pushed open: the push style grasps it as the waypoint one does.
    let env = Env::new("OpenDrawer", 0, Split::Train).unwrap();
    let (mut w, mut p) = (Expert::new(&env, 0), Expert::new(&env, 0).with_approach(&env, Approach::Push));
    assert_eq!(w.actions(&env), p.actions(&env));
    assert_eq!(w.progress(), p.progress());
}

#[test]
fn reached_counts_only_the_stages_the_hand_really_got_through() {
    // A hand that never moves: every stage of the drawer script times out in turn, so the
    // script's stage at the horizon is 3, but nothing was reached, and the closest approach to
    // the first target (above the handle) is where the hand started from.
    let mut env = Env::new("OpenDrawer", 3, Split::Train).unwrap();
    let mut shadow = Expert::new(&env, 3).with_noise(0.0).with_gain(0.3).with_max_action(0.4);
    let first = shadow.current_target(&env).unwrap().0;
    let start = env.eef_pose().0;
    let idle = [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0];
    while !env.step(&idle).done {
        shadow.actions(&env);
    }
    assert_eq!(shadow.progress().0, 3, "the timeouts carried the script to the pull stage");
    let (reached, dist) = shadow.reached();
    assert_eq!(reached, 0);
    let d0 = ((0..3).map(|i| (first[i] - start[i]).powi(2)).sum::<f64>()).sqrt();
    let d = dist.unwrap();
    assert!((d - d0).abs() < 0.02 && d > 0.1, "closest approach {d:.3} m, start {d0:.3} m from the first target");
    // The expert driving itself reaches the handle (above it, down, the grasp's wait) and is
    // pulling when the drawer counts as open.
    let mut env = Env::new("OpenDrawer", 3, Split::Train).unwrap();
    let mut ex = Expert::new(&env, 3).with_gain(0.3).with_max_action(0.4);
    loop {
        let a = ex.actions(&env);
        if env.step(&a.executed).done {
            break;
        }
    }
    assert!(env.check_success());
    assert_eq!(ex.reached().0, 3, "above, at the handle, the wait: {:?}", ex.reached());
}
