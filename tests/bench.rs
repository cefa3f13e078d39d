//! `vla-mesh bench` through the real binary, on the tiny Foundry-VLA preset: the table's share
//! of the CPU and the roofline floors below it must follow from the ceilings and the FLOPs the
//! same run printed, and bad arguments are refused with a message naming them.
//!
//! Nothing here judges speed (that is BENCHMARKS.md's job); what is checked is that the numbers
//! printed are consistent with each other, on whatever kernels this machine has.

mod common;

use std::collections::HashMap;
use std::process::{Command, Output};

use common::{scratch, tiny_model, BIN};

fn bench(args: &[&str]) -> Output {
    Command::new(BIN)
        .arg("bench")
        .args(args)
        .output()
        .expect("run vla-mesh bench")
}

/// The number before the first `unit` in `line` (`"... 788.5 GFLOP/s ..."` → 788.5 for
/// `" GFLOP/s"`), an opening parenthesis dropped.
fn number_before(line: &str, unit: &str) -> f64 {
    let head = &line[..line
        .find(unit)
        .unwrap_or_else(|| panic!("{unit:?} in {line:?}"))];
    let word = head.rsplit(' ').next().unwrap().trim_start_matches('(');
    word.parse()
        .unwrap_or_else(|e| panic!("{word:?} in {line:?}: {e}"))
}

/// `|got − want|` within `rel` of `want`, plus what printing `got` with three digits loses.
fn assert_near(got: f64, want: f64, rel: f64, what: &str) {
    assert!(
        (got - want).abs() <= rel * want.abs() + 0.005 * got.abs(),
        "{what}: printed {got}, the printed inputs give {want}"
    );
}

#[test]
fn shares_and_floors_follow_from_the_ceilings_of_the_same_run() {
    let dir = scratch("bench-ceilings");
    let model = tiny_model(&dir);
    let out = bench(&[
        "--model",
        model.to_str().unwrap(),
        "--batch",
        "1,2",
        "--precision",
        "f32,bf16",
        "--repeats",
        "1",
        "--no-gemm-baseline",
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "bench failed: {}\n{stdout}",
        String::from_utf8_lossy(&out.stderr)
    );

    // Each precision has a ceiling line: a rate, or why none was measured.
    let mut ceilings: HashMap<&str, Option<f64>> = HashMap::new();
    for line in stdout.lines() {
        for precision in ["f32", "bf16"] {
            if let Some(rest) = line.strip_prefix(&format!("{precision} ceiling: ")) {
                let ceiling = match rest.strip_prefix("none measured (") {
                    Some(why) => {
                        assert!(why.len() > 1, "no reason given: {line}");
                        None
                    }
                    None => {
                        let c = number_before(line, " GFLOP/s");
                        assert!(c > 0.0, "{line}");
                        Some(c)
                    }
                };
                assert!(
                    ceilings.insert(precision, ceiling).is_none(),
                    "two lines for {precision}"
                );
            }
        }
    }
    assert_eq!(ceilings.len(), 2, "ceiling lines missing:\n{stdout}");

    let memory = stdout.lines().find(|l| l.starts_with("memory: "));
    let memory_measured = match memory {
        Some(l) if l.contains(" GB/s read on ") => true,
        Some(l) if l.contains("none measured (") => false,
        _ => panic!("no memory line:\n{stdout}"),
    };

    // Table rows: `<precision> on <kernel> batch stage time ms/req GFLOP GFLOP/s share MiB`.
    let header = stdout
        .lines()
        .find(|l| l.starts_with("mode "))
        .expect("table header");
    assert!(header.contains("of CPU"), "{header}");
    // GFLOP per (precision, batch, stage), for the floors below.
    let mut gflop: HashMap<(String, String, String), f64> = HashMap::new();
    for line in stdout.lines() {
        let cells: Vec<&str> = line.split_whitespace().collect();
        if cells.len() != 11 || cells[1] != "on" || !ceilings.contains_key(cells[0]) {
            continue;
        }
        let work: f64 = cells[7].parse().expect("GFLOP");
        let rate: f64 = cells[8].parse().expect("GFLOP/s");
        let key = (
            cells[0].to_owned(),
            cells[3].to_owned(),
            cells[4].to_owned(),
        );
        assert!(gflop.insert(key, work).is_none(), "two rows like {line}");
        match ceilings[cells[0]] {
            Some(c) => {
                let share: f64 = cells[9].trim_end_matches('%').parse().expect("share");
                assert!(
                    (share - 100.0 * rate / c).abs() <= 0.5 + 100.0 * 0.05 / c + 1e-9,
                    "{line}: {share}% of {c} GFLOP/s is not {rate} GFLOP/s"
                );
            }
            None => assert_eq!(cells[9], "-", "{line}"),
        }
    }
    // Two precisions × two batch sizes × three stages and the total.
    assert_eq!(gflop.len(), 16, "{stdout}");

    // `batch B, P: floor F ms = vision X (compute) + llm Y (memory) + flow Z (…); LABEL took T ms
    // (R× the floor)`: the sum of the stages, each no shorter than its FLOPs at the ceiling and
    // equal to them where compute bounds it.
    let mut floors = 0;
    for line in stdout.lines().filter(|l| l.contains(": floor ")) {
        floors += 1;
        let (head, rest) = line.split_once(": floor ").unwrap();
        let (batch, precision) = head
            .strip_prefix("batch ")
            .and_then(|h| h.split_once(", "))
            .unwrap_or_else(|| panic!("{line}"));
        let c = ceilings[precision].unwrap_or_else(|| panic!("a floor without a ceiling: {line}"));
        let floor_ms = number_before(line, " ms =");
        let (terms, took) = rest
            .split_once(" ms = ")
            .unwrap()
            .1
            .split_once("; ")
            .unwrap();
        let mut sum = 0.0;
        for term in terms.split(" + ") {
            let words: Vec<&str> = term.split(' ').collect();
            assert_eq!(words.len(), 3, "{term} in {line}");
            let ms: f64 = words[1].parse().expect("stage floor");
            sum += ms;
            let key = (precision.to_owned(), batch.to_owned(), words[0].to_owned());
            let compute_ms = gflop[&key] / c * 1e3;
            match words[2] {
                "(compute)" => assert_near(ms, compute_ms, 0.01, line),
                "(memory)" => assert!(ms >= compute_ms * 0.99, "{term} under its compute: {line}"),
                other => panic!("{other} in {line}"),
            }
        }
        assert_near(floor_ms, sum, 0.01, line);
        let took_ms = number_before(took, " ms (");
        let times = number_before(took, "× the floor");
        assert_near(times, took_ms / floor_ms, 0.01, line);
        assert!(times >= 1.0, "faster than the machine allows: {line}");
    }
    let expected = match memory_measured {
        true => ceilings.values().filter(|c| c.is_some()).count() * 2,
        false => 0,
    };
    assert_eq!(floors, expected, "{stdout}");
}

#[test]
fn bad_arguments_are_refused_with_what_is_wrong() {
    let dir = scratch("bench-refusals");
    let model = tiny_model(&dir);
    let model = model.to_str().unwrap();
    let missing = dir.join("nowhere");
    for (args, needle) in [
        (
            vec!["--model", model, "--batch", "0"],
            "--batch needs sizes of at least 1",
        ),
        (
            vec!["--model", model, "--stages", "vision,optics"],
            "`optics`",
        ),
        (vec!["--model", model, "--precision", "fp8"], "fp8"),
        (
            vec!["--model", missing.to_str().unwrap()],
            "neither config.yaml",
        ),
    ] {
        let out = bench(&args);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success(), "{args:?} was accepted");
        assert!(
            stderr.contains(needle),
            "{args:?}: {stderr:?} lacks {needle:?}"
        );
        assert!(!stderr.contains("panicked"), "{args:?}: {stderr}");
    }
}
