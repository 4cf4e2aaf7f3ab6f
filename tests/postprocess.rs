//! Association against the upstream post-processing cases, and hand-built scenes whose ids are
//! reasoned out below.

mod common;
use common::case;
use powerbev::parity;
use powerbev::postprocess::{find_centres, predict_instance, trajectories, PostParams};
use powerbev::tensors::TensorFile;

#[test]
fn upstream_post_cases_match_exactly() {
    for name in [
        "post_long",
        "post_short",
        "post_rect",
        "post_many",
        "post_empty",
    ] {
        let f = TensorFile::read(&case(&format!("{name}.case.safetensors"))).unwrap();
        let r = serde_json::to_value(parity::post_case(&f).unwrap()).unwrap();
        eprintln!("{name}: {r}");
        assert_eq!(r["instance"]["mismatched_cells"], 0, "{name}");
        assert_eq!(r["trajectories"]["ids_match"], true, "{name}");
        assert!(
            r["trajectories"]["max_abs"].as_f64().unwrap() <= 1e-4,
            "{name}"
        );
        assert_eq!(r["pass"], true, "{name}");
    }
}

#[test]
fn network_case_instances_from_reference_outputs() {
    for name in ["small_b0", "small_b4", "nusc/nuscenes"] {
        let f = TensorFile::read(&case(&format!("{name}.case.safetensors"))).unwrap();
        let cfg = powerbev::Config::from_json_str(f.meta("config").unwrap()).unwrap();
        let p = PostParams::for_config(&cfg);
        let ours = powerbev::postprocess::predict_instance_tensor(
            &f.f32("segmentation").unwrap(),
            &f.f32("instance_flow").unwrap(),
            &p,
        )
        .unwrap();
        let a: Vec<i64> = ours.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<i64> = f
            .get("instance")
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(a, b, "{name}");
    }
}

#[test]
fn metrics_case_within_1e6() {
    let f = TensorFile::read(&case("metrics.case.safetensors")).unwrap();
    let r = serde_json::to_value(parity::metrics_case(&f).unwrap()).unwrap();
    eprintln!("{r}");
    assert_eq!(r["pass"], true);
}

/// A hand-made scene: T frames of logits (2 classes) and flow on an H x W grid.
struct Scene {
    t: usize,
    h: usize,
    w: usize,
    seg: Vec<f32>,
    flow: Vec<f32>,
}

impl Scene {
    fn new(t: usize, h: usize, w: usize) -> Self {
        let mut seg = vec![0f32; t * 2 * h * w];
        // Background everywhere: class 0 logit 3, class 1 logit 0.
        for ti in 0..t {
            for i in 0..h * w {
                seg[ti * 2 * h * w + i] = 3.0;
            }
        }
        Scene {
            t,
            h,
            w,
            seg,
            flow: vec![0f32; t * 2 * h * w],
        }
    }
    fn set_logit(&mut self, t: usize, r: usize, c: usize, vehicle: f32) {
        let hw = self.h * self.w;
        self.seg[t * 2 * hw + r * self.w + c] = 0.0;
        self.seg[t * 2 * hw + hw + r * self.w + c] = vehicle;
    }
    /// A 3x3 vehicle centred at (r, c) in frame t, every pixel's flow pointing by (dr, dc).
    fn block(&mut self, t: usize, r: i64, c: i64, dr: f32, dc: f32) {
        let hw = self.h * self.w;
        for rr in r - 1..=r + 1 {
            for cc in c - 1..=c + 1 {
                if rr < 0 || cc < 0 || rr >= self.h as i64 || cc >= self.w as i64 {
                    continue;
                }
                let (ru, cu) = (rr as usize, cc as usize);
                self.set_logit(t, ru, cu, 6.0);
                self.flow[t * 2 * hw + ru * self.w + cu] = dc;
                self.flow[t * 2 * hw + hw + ru * self.w + cu] = dr;
            }
        }
    }
    /// A t=0 block whose pixels point at the centre (cr, cc) of the vehicle at t-1.
    fn block_to_centre(&mut self, r: i64, c: i64, cr: i64, cc: i64) {
        let hw = self.h * self.w;
        for rr in r - 1..=r + 1 {
            for col in c - 1..=c + 1 {
                let (ru, cu) = (rr as usize, col as usize);
                self.set_logit(1, ru, cu, 6.0);
                self.flow[2 * hw + ru * self.w + cu] = (cc - col) as f32;
                self.flow[3 * hw + ru * self.w + cu] = (cr - rr) as f32;
            }
        }
    }
    /// The t-1 frame: a probability peak at (r, c) over a softer 3x3 plateau.
    fn centre(&mut self, r: usize, c: usize) {
        for rr in r.saturating_sub(1)..=(r + 1).min(self.h - 1) {
            for cc in c.saturating_sub(1)..=(c + 1).min(self.w - 1) {
                self.set_logit(0, rr, cc, 2.0);
            }
        }
        self.set_logit(0, r, c, 5.0);
    }
    fn run(&self, p: &PostParams) -> Vec<i64> {
        predict_instance(&self.seg, &self.flow, (self.t, 2, self.h, self.w), p).unwrap()
    }
    fn id(&self, out: &[i64], t: usize, r: usize, c: usize) -> i64 {
        out[t * self.h * self.w + r * self.w + c]
    }
}

fn params(k: usize) -> PostParams {
    PostParams {
        threshold: 0.1,
        nms_kernel: k,
        max_centres: 100,
        vehicle_id: 1,
    }
}

#[test]
fn two_vehicles_crossing_keep_their_ids() {
    // A drives right along row 5 (cols 3,5,7,9,11 in frames 1..5); B drives down column 9
    // (rows 5,8,11,14,17): A passes (5,9) in frame 4, where B was in frame 1.
    // At t-1 A was centred at (5,1) and B at (2,9). Row-major, B's centre comes first: B = 1,
    // A = 2.
    let mut s = Scene::new(6, 20, 20);
    s.centre(5, 1);
    s.centre(2, 9);
    s.block_to_centre(5, 3, 5, 1);
    s.block_to_centre(5, 9, 2, 9);
    for t in 2..6 {
        let ac = 3 + 2 * (t as i64 - 1);
        let br = 5 + 3 * (t as i64 - 1);
        s.block(t, 5, ac, 0.0, -2.0);
        s.block(t, br, 9, -3.0, 0.0);
    }
    let out = s.run(&params(3));
    assert!(out[..400].iter().all(|&v| v == 0), "frame 0 is all zeros");
    for t in 1..6 {
        let ac = 3 + 2 * (t - 1);
        let br = 5 + 3 * (t - 1);
        for d in [-1i64, 0, 1] {
            for e in [-1i64, 0, 1] {
                assert_eq!(
                    s.id(&out, t, (5 + d) as usize, (ac as i64 + e) as usize),
                    2,
                    "A, frame {t}"
                );
                assert_eq!(
                    s.id(&out, t, (br as i64 + d) as usize, (9 + e) as usize),
                    1,
                    "B, frame {t}"
                );
            }
        }
    }
    let fg: usize = out.iter().filter(|&&v| v != 0).count();
    assert_eq!(fg, 5 * 2 * 9, "only the vehicles carry ids");
    // Trajectories: A's mean cell (col, row) per frame.
    let tr = trajectories(&out, (6, 20, 20), None);
    assert_eq!(tr.len(), 2);
    let a = tr.iter().find(|x| x.id == 2).unwrap();
    assert!(a.cells[0].is_none());
    assert_eq!(a.cells[4], Some([9.0, 5.0]));
    let b = tr.iter().find(|x| x.id == 1).unwrap();
    assert_eq!(b.cells[5], Some([9.0, 17.0]));
}

#[test]
fn vehicle_leaving_the_grid_and_one_appearing_later() {
    // A at t=0 centred (10,15), moving right 3 cells a frame: frame 2 at (10,18) (cols 17..19
    // in the grid), frame 3 at (10,21): outside, so no cell carries its id.
    // C appears in frame 3 at (3,3); its flow points at background in frame 2, so upstream's
    // association gives it id 0 (ids are only born at t=0).
    let mut s = Scene::new(6, 20, 20);
    s.centre(10, 12);
    s.block_to_centre(10, 15, 10, 12);
    s.block(2, 10, 18, 0.0, -3.0);
    s.block(3, 10, 21, 0.0, -3.0);
    s.block(3, 3, 3, 0.0, 0.0);
    // A foreground pixel whose flow leaves the grid samples zeros.
    s.set_logit(2, 0, 0, 6.0);
    let hw = 400;
    s.flow[2 * 2 * hw] = -5.0;
    s.flow[2 * 2 * hw + hw] = -5.0;
    let out = s.run(&params(3));
    for c in 14..=16 {
        assert_eq!(s.id(&out, 1, 10, c), 1);
    }
    for c in 17..=19 {
        assert_eq!(s.id(&out, 2, 10, c), 1, "frame 2 col {c}");
    }
    assert_eq!(s.id(&out, 2, 0, 0), 0, "flow out of the grid samples zero");
    assert!(
        out[3 * hw..].iter().all(|&v| v == 0),
        "A left; C was never given an id"
    );
}

#[test]
fn even_kernel_uses_next_odd_and_works() {
    // X_BOUND[1] = 20: round(350 / 20) = round(17.5) = 18 with Python's half-to-even rounding.
    let p = PostParams::for_extent(20.0);
    assert_eq!(p.nms_kernel, 18);
    assert_eq!(p.effective_kernel(), 19);
    assert_eq!(PostParams::for_extent(25.0).effective_kernel(), 15);
    assert_eq!(PostParams::for_extent(50.0).effective_kernel(), 7);
    assert_eq!(PostParams::for_extent(15.0).effective_kernel(), 23);
    // Two peaks 9 cells apart: within the 19-window (radius 9) only the stronger survives;
    // with a 17-window (radius 8) both do.
    let (h, w) = (30, 30);
    let mut prob = vec![0f32; h * w];
    prob[10 * w + 5] = 0.9;
    prob[10 * w + 14] = 0.8;
    assert_eq!(find_centres(&prob, h, w, &p), vec![(10, 5)]);
    assert_eq!(
        find_centres(&prob, h, w, &params(17)),
        vec![(10, 5), (10, 14)]
    );
    // A whole scene with the even kernel runs.
    let mut s = Scene::new(6, 30, 30);
    s.centre(10, 10);
    s.block_to_centre(10, 12, 10, 10);
    let out = s.run(&p);
    assert_eq!(s.id(&out, 1, 10, 12), 1);
}

#[test]
fn empty_scene_gives_no_instances() {
    let s = Scene::new(6, 16, 24);
    let out = s.run(&params(7));
    assert!(out.iter().all(|&v| v == 0));
    assert!(trajectories(&out, (6, 16, 24), None).is_empty());
}

#[test]
fn centre_cap_keeps_first_in_row_major_order() {
    let (h, w) = (40, 40);
    let mut prob = vec![0f32; h * w];
    for r in (0..h).step_by(4) {
        for c in (0..w).step_by(4) {
            prob[r * w + c] = 0.5;
        }
    }
    let mut p = params(3);
    p.max_centres = 7;
    let c = find_centres(&prob, h, w, &p);
    assert_eq!(
        c,
        vec![(0, 0), (0, 4), (0, 8), (0, 12), (0, 16), (0, 20), (0, 24)]
    );
    // Below the threshold nothing is a centre.
    let low = vec![0.1f32; h * w];
    assert!(find_centres(&low, h, w, &p).is_empty());
}
