//! Ground-truth labels built from the nuScenes annotations equal upstream's on every evaluated
//! sample of the shared evaluation case (made by the real devkit, upstream's dataset and OpenCV).

mod common;
use common::case;
use powerbev::io::nuscenes::NuScenes;
use powerbev::labels::{labels, Annotations, LabelOptions};
use powerbev::tensors::TensorFile;
use powerbev::Config;

#[test]
fn labels_equal_upstream_on_every_mini_val_window() {
    let f = TensorFile::read(&case("nusc_eval/eval.case.safetensors")).unwrap();
    let cfg = Config::from_json_str(f.meta("config").unwrap()).unwrap();
    let nusc = NuScenes::open(&case("nusc_eval/nuscenes"), f.meta("version").unwrap()).unwrap();
    let anns = Annotations::load(&nusc).unwrap();
    let samples: Vec<String> = serde_json::from_str(f.meta("samples").unwrap()).unwrap();
    assert_eq!(samples.len(), 5);
    for (k, tok) in samples.iter().enumerate() {
        let l = labels(&nusc, &anns, &cfg, &LabelOptions::default(), tok).unwrap();
        let seg: Vec<i64> = f
            .get(&format!("label_segmentation_{k}"))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let inst: Vec<i64> = f
            .get(&format!("label_instance_{k}"))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let flow: Vec<f32> = f
            .get(&format!("label_flow_{k}"))
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let d_seg = seg
            .iter()
            .zip(&l.segmentation)
            .filter(|(a, b)| a != b)
            .count();
        let d_inst = inst.iter().zip(&l.instance).filter(|(a, b)| a != b).count();
        let d_flow = flow
            .iter()
            .zip(&l.flow)
            .filter(|(a, b)| (**a - **b).abs() > 1e-4)
            .count();
        eprintln!(
            "window {k} ({tok}): {} fg cells, {} instances; differ: seg {d_seg}, instance {d_inst}, flow {d_flow}",
            seg.iter().filter(|&&v| v > 0).count(),
            {
                let mut v: Vec<i64> = inst.clone();
                v.sort_unstable();
                v.dedup();
                v.len() - 1
            }
        );
        assert_eq!(seg.len(), l.segmentation.len());
        assert_eq!((d_seg, d_inst, d_flow), (0, 0, 0), "window {k}");
    }
}
