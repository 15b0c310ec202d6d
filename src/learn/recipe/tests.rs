use super::*;

const TOUR: &str = r#"
name = "tour"
[data]
split = "episode"
[[data.generate]]
episodes = 2
targets = "P1"
seed = 3
[model]
preset = "small"
[schedule]
epochs = 2
window-stride = 4
[[round]]
rollouts = [{ targets = "missed", runs = 1, seed = 101 }]
train = { epochs = 1 }
average = true
[choose]
seeds = [7]
timeout_s = 3
[report]
seeds = [301]
runs = 1
"#;

fn parse(text: &str) -> Result<Recipe, RecipeError> {
    Recipe::parse(text, Path::new("r.toml"))
}

#[test]
fn a_recipe_reads_its_sections_and_names_its_rounds() {
    let r = parse(TOUR).unwrap();
    assert_eq!(r.rounds[0].name, "r1");
    assert_eq!(r.schedule.get("window_stride").and_then(|v| v.as_integer()), Some(4), "kebab keys are train's flags too");
    let k = r.round_keys(&r.rounds[0]);
    assert_eq!(k.get("epochs").and_then(|v| v.as_integer()), Some(1), "the round's key over the recipe's");
    assert_eq!(k.get("preset").and_then(|v| v.as_str()), Some("small"));
    assert_eq!(k.get("split").and_then(|v| v.as_str()), Some("episode"));
    assert_eq!(r.choose.as_ref().unwrap().trial.get("timeout_s").and_then(|v| v.as_integer()), Some(3));
    // Resolved and read back: the same recipe.
    let again = parse(&r.to_toml()).unwrap();
    assert_eq!(again, r, "{}", r.to_toml());
}

#[test]
fn a_reporting_seed_that_chooses_anything_is_refused_naming_what_it_chooses() {
    for (from, to, role) in [("seeds = [7]", "seeds = [301]", "choosing seed"), ("seed = 101", "seed = 301", "rollouts seed of round r1"), ("seed = 3", "seed = 301", "demonstrations seed")] {
        let text = TOUR.replacen(from, to, 1);
        let e = parse(&text).unwrap_err().to_string();
        assert!(e.contains("r.toml") && e.contains("[report] seed 301") && e.contains(role), "{e}");
    }
    // Real-time reporting seeds too.
    let e = parse(&format!("{TOUR}realtime_seeds = [7]\n")).map(|_| ()).unwrap_err().to_string();
    assert!(e.contains("seed 7"), "{e}");
    let r = parse(TOUR).unwrap();
    assert!(r.reporting_seed_that_chooses().is_none());
    assert_eq!(r.reporting_seeds(), vec![301]);
}

#[test]
fn keys_in_the_wrong_place_or_set_by_the_recipe_are_refused_with_where_they_go() {
    let cases = [
        (TOUR.replace("epochs = 2\n", "epochs = 2\npositions = true\n"), "[schedule] positions: it belongs in [model]"),
        (TOUR.replace("preset = \"small\"", "preset = \"small\"\nout = \"x\""), "[model] out: the recipe sets it"),
        (TOUR.replace("preset = \"small\"", "preset = \"small\"\nwings = 2"), "[model] wings: not one of train's keys"),
        (TOUR.replace("train = { epochs = 1 }", "train = { init = \"x\" }"), "train.init: the recipe sets it"),
        (TOUR.replace("runs = 1, seed = 101", "runs = 1, seed = 101, relabel = \"x\""), "relabel: the recipe sets it"),
        (TOUR.replace("runs = 1, seed = 101", "runs = 1, seed = 101, mode = \"realtime\""), "rollouts run in lockstep"),
        (TOUR.replace("split = \"episode\"\n", ""), "[data] split"),
        (TOUR.replace("[[round]]", "[[round]]\nname = \"base\""), "its own name"),
        (TOUR.replace("name = \"tour\"", "name = \"tour\"\nepochs = 3"), "not a recipe"),
    ];
    for (text, want) in cases {
        let e = parse(&text).map(|_| ()).unwrap_err().to_string();
        assert!(e.contains(want) && e.starts_with("r.toml"), "want `{want}`: {e}");
    }
    let no_choose = TOUR.split("[choose]").next().unwrap().to_string();
    let e = parse(&no_choose).unwrap_err().to_string();
    assert!(e.contains("average = true needs [choose]"), "{e}");
}

#[test]
fn an_override_goes_to_its_section_and_the_rounds_inherit_it() {
    let mut r = parse(TOUR).unwrap();
    r.set("lr", toml::Value::Float(1e-3), Path::new("r.toml")).unwrap();
    r.set("split", "anatomy".into(), Path::new("r.toml")).unwrap();
    assert_eq!(r.schedule.get("lr").and_then(|v| v.as_float()), Some(1e-3));
    assert_eq!(r.round_keys(&r.rounds[0]).get("lr").and_then(|v| v.as_float()), Some(1e-3));
    assert_eq!(r.data.split.as_deref(), Some("anatomy"));
    assert!(r.set("wings", toml::Value::Integer(2), Path::new("r.toml")).is_err());
}

#[test]
fn the_most_runs_reached_goes_on_then_the_fewest_hand_backs_then_as_ties_say() {
    let t = |k: usize, h: usize| Tally { by_target: [("P1".to_string(), (k, 9))].into(), handbacks: h };
    let c = vec![("base".to_string(), t(5, 0)), ("r1".to_string(), t(7, 1)), ("r1-avg".to_string(), t(7, 0))];
    assert_eq!(choose(&c, Ties::Newest), 2);
    let c = vec![("base".to_string(), t(7, 0)), ("r1".to_string(), t(7, 0))];
    assert_eq!(choose(&c, Ties::Newest), 1);
    assert_eq!(choose(&c, Ties::Incumbent), 0);
}

#[test]
fn a_tally_reads_trials_csv_and_names_what_was_missed() {
    let csv = "target,run,seed,reached,time_s,wall_contacts,mean_centreline_mm,closest_mm,ended_near,wrong_branch,wrong_branch_s,bifurcations,bifurcations_right,handed_back,step_ms_p50\nP1,0,1,true,1,0,0,0,,,,0,0,,1\nP2,0,1,false,1,0,0,0,,,,0,0,\"stale plan\",1\nP2,1,1,true,1,0,0,0,,,,0,0,,1\n";
    let t = tally_of_csv(csv).unwrap();
    assert_eq!((t.reached(), t.runs(), t.handbacks), (2, 3, 1));
    assert_eq!(t.missed(), vec!["P2".parse::<crate::rig::Target>().unwrap()]);
    assert!(tally_of_csv("x,y\n").unwrap_err().contains("header"));
}

#[test]
fn the_time_left_is_the_mean_of_each_kind_and_says_when_a_kind_is_unmeasured() {
    let mut s = State::default();
    s.steps.insert("a".into(), StepRecord { kind: "train".into(), secs: 10.0 });
    s.steps.insert("b".into(), StepRecord { kind: "train".into(), secs: 30.0 });
    assert_eq!(s.left(&["train", "train"]), (40.0, false));
    assert_eq!(s.left(&["train", "trial"]), (20.0, true));
}

/// Every `train` flag has its place in a recipe: a section, or the recipe sets it.
#[test]
fn every_train_flag_is_placed_in_a_recipe() {
    let cmd = crate::cli::command();
    let train = cmd.find_subcommand("train").expect("train");
    for a in train.get_arguments() {
        let id = a.get_id().as_str();
        if ["help", "force"].contains(&id) {
            continue;
        }
        assert!(section_of(id).is_some() || RECIPE_SETS.contains(&id), "train's --{id} has no place in a recipe (learn::recipe's key lists)");
    }
}
