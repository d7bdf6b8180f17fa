//! The EDM teacher (`teacher.*`, docs/model-format.md): `edm:N` runs it,
//! `cd` runs the student, a teacher-less model refuses `edm:N` unless the
//! student is asked for explicitly, and the arena plan counts the teacher's
//! weights and nothing else.

use semradiff_runtime::kernels::Serial;
use semradiff_runtime::ptv3::weights::{Dims, WeightSource};
use semradiff_runtime::radar::Pose;
use semradiff_runtime::semradiff::model::{
    InferOptions, ModelConfig, ModelLimits, SemanticPoint, Stage2Network, STAGE2_PREFIX, TEACHER_PREFIX,
};
use semradiff_runtime::semradiff::pipeline::Pipeline;
use semradiff_runtime::semradiff::precond::Preconditioning;
use semradiff_runtime::semradiff::sampler::SamplerKind;
use semradiff_runtime::{Arena, Error};
use semradiff_tests::generated::GeneratedWeights;
use semradiff_tools::sim::{SimConfig, Simulator};
use std::sync::OnceLock;

/// Four frames of the tiny simulated sequence (seed 13).
fn sequence() -> &'static (Vec<Vec<f32>>, Vec<Pose>) {
    static SEQ: OnceLock<(Vec<Vec<f32>>, Vec<Pose>)> = OnceLock::new();
    SEQ.get_or_init(|| {
        let sim = Simulator::new(SimConfig::preset("tiny", 13, 4).unwrap()).unwrap();
        let cubes = (0..4).map(|i| sim.frame(i, 2).unwrap().cube).collect();
        (cubes, sim.poses.clone())
    })
}

/// A model whose `stage2.*` tensors are another source's `teacher.*` ones
/// (and without any `teacher.*`): the teacher shipped as a v1 student.
struct TeacherAsStudent<'w>(&'w GeneratedWeights);

impl TeacherAsStudent<'_> {
    fn name(n: &str) -> Option<String> {
        if n.starts_with(TEACHER_PREFIX) {
            return None;
        }
        Some(match n.strip_prefix(STAGE2_PREFIX) {
            Some(rest) => format!("{TEACHER_PREFIX}{rest}"),
            None => n.to_string(),
        })
    }
}

impl WeightSource for TeacherAsStudent<'_> {
    fn dims(&self, name: &str) -> Option<Dims> {
        self.0.dims(&Self::name(name)?)
    }

    fn read(&self, name: &str, out: &mut [f32]) -> Result<(), Error> {
        let n = Self::name(name).ok_or(Error::WeightRead { reason: "no such tensor" })?;
        self.0.read(&n, out)
    }

    fn visit_names(&self, f: &mut dyn FnMut(&str)) {
        self.0.visit_names(&mut |n| {
            if !n.starts_with(TEACHER_PREFIX) {
                f(n)
            }
        });
    }
}

/// `inner` without the tensor `missing`.
struct Without<'w> {
    inner: &'w dyn WeightSource,
    missing: &'w str,
}

impl WeightSource for Without<'_> {
    fn dims(&self, name: &str) -> Option<Dims> {
        if name == self.missing {
            None
        } else {
            self.inner.dims(name)
        }
    }

    fn read(&self, name: &str, out: &mut [f32]) -> Result<(), Error> {
        self.inner.read(name, out)
    }

    fn visit_names(&self, f: &mut dyn FnMut(&str)) {
        self.inner.visit_names(&mut |n| {
            if n != self.missing {
                f(n)
            }
        });
    }
}

fn limits(cfg: &ModelConfig) -> ModelLimits {
    ModelLimits { max_edm_steps: 2, ..ModelLimits::for_config(cfg, 1) }
}

/// The points of the last frame (and the Stage II output bits) with `sampler`.
fn run(
    cfg: &ModelConfig,
    src: &dyn WeightSource,
    sampler: &SamplerKind,
    edm_on_student: bool,
) -> Result<(Vec<SemanticPoint>, Vec<u32>), Error> {
    let lim = limits(cfg);
    let plan = Pipeline::plan(cfg, &lim)?;
    let mut buf = vec![0u8; plan.bytes_unaligned()];
    let mut arena = Arena::new(&mut buf);
    let mut pipe = Pipeline::new(cfg, &lim, src, &mut arena)?;
    assert_eq!(arena.high_water(), plan.bytes(), "the plan is what the pipeline carves");
    let (cubes, poses) = sequence();
    for (c, p) in cubes.iter().zip(poses) {
        pipe.push_frame(c, p)?;
    }
    let opts = InferOptions { seed: 5, sampler: Some(sampler), clock: None, edm_on_student };
    let stats = pipe.infer(&opts, &Serial)?;
    assert!(stats.model.l > 0, "no kept voxels: the comparison would be vacuous");
    let x = pipe.model().stage2_output().iter().map(|v| v.to_bits()).collect();
    Ok((pipe.points().to_vec(), x))
}

#[test]
fn edm_runs_the_teacher_and_cd_the_student() {
    let student_only = ModelConfig::preset("tiny").unwrap();
    let with_teacher = student_only.clone().with_teacher();
    let w = GeneratedWeights::for_model(&with_teacher, 7).unwrap();
    let edm = SamplerKind::EdmHeun { steps: 2 };
    let cd = SamplerKind::one_step(&with_teacher.sigma);

    let teacher = run(&with_teacher, &w, &edm, false).unwrap();
    let student_edm = run(&with_teacher, &w, &edm, true).unwrap();
    assert_ne!(teacher.1, student_edm.1, "the teacher's weights differ from the student's: so must edm:2");

    // The same teacher shipped as the Stage II of a v1 (student-only) model,
    // run with the flag: the same bits.
    let v1 = run(&student_only, &TeacherAsStudent(&w), &edm, true).unwrap();
    assert_eq!(teacher, v1);

    // `cd` runs the student: a teacher beside it changes nothing.
    let w_plain = GeneratedWeights::for_model(&student_only, 7).unwrap();
    assert_eq!(run(&with_teacher, &w, &cd, false).unwrap(), run(&student_only, &w_plain, &cd, false).unwrap());
    // And the flag only concerns edm:N.
    assert_eq!(run(&with_teacher, &w, &cd, true).unwrap(), run(&with_teacher, &w, &cd, false).unwrap());
    // Under the flag, edm:2 on the student is the same with or without a teacher in the file.
    assert_eq!(run(&student_only, &w_plain, &edm, true).unwrap(), student_edm);
}

#[test]
fn the_network_and_preconditioning_of_each_sampler() {
    let cfg = ModelConfig::preset("tiny").unwrap();
    let t = cfg.clone().with_teacher();
    let edm = SamplerKind::EdmHeun { steps: 40 };
    let cd = SamplerKind::one_step(&cfg.sigma);
    let student = (Stage2Network::Student, Preconditioning::Consistency);
    assert_eq!(cfg.stage2_network_for(&cd, false).unwrap(), student);
    assert_eq!(t.stage2_network_for(&cd, true).unwrap(), student);
    assert_eq!(t.stage2_network_for(&edm, false).unwrap(), (Stage2Network::Teacher, Preconditioning::Edm));
    assert_eq!(t.stage2_network_for(&edm, true).unwrap(), (Stage2Network::Student, Preconditioning::Edm));
    assert_eq!(cfg.stage2_network_for(&edm, true).unwrap(), (Stage2Network::Student, Preconditioning::Edm));
    match cfg.stage2_network_for(&edm, false) {
        Err(Error::BadConfig { field: "sampler", reason }) => assert!(reason.contains("edm_on_student"), "{reason}"),
        other => panic!("{other:?}"),
    }
}

#[test]
fn edm_without_a_teacher_is_refused_unless_asked_for_the_student() {
    let cfg = ModelConfig::preset("tiny").unwrap();
    let w = GeneratedWeights::for_model(&cfg, 7).unwrap();
    let edm = SamplerKind::EdmHeun { steps: 2 };
    match run(&cfg, &w, &edm, false) {
        Err(Error::BadConfig { field: "sampler", reason }) => assert!(reason.contains("no teacher"), "{reason}"),
        other => panic!("{other:?}"),
    }
    run(&cfg, &w, &edm, true).unwrap();
}

#[test]
fn teacher_tensors_and_configuration_must_agree() {
    let cfg = ModelConfig::preset("tiny").unwrap();
    let with_teacher = cfg.clone().with_teacher();
    let w = GeneratedWeights::for_model(&with_teacher, 7).unwrap();
    let cd = SamplerKind::one_step(&cfg.sigma);
    // Teacher tensors, no teacher in the configuration.
    match run(&cfg, &w, &cd, false) {
        Err(Error::BadConfig { field: "stage2_networks.teacher", .. }) => {}
        other => panic!("{other:?}"),
    }
    // A teacher in the configuration, a tensor of it missing.
    let missing = "teacher.backbone.dec.dec0.block0.emb_proj.weight";
    assert!(w.dims(missing).is_some());
    match run(&with_teacher, &Without { inner: &w, missing }, &cd, false) {
        Err(Error::WeightMismatch { .. }) => {}
        other => panic!("{other:?}"),
    }
    // No teacher tensor at all: the same error.
    let plain = GeneratedWeights::for_model(&cfg, 7).unwrap();
    assert!(matches!(run(&with_teacher, &plain, &cd, false), Err(Error::WeightMismatch { .. })));
}

/// The teacher adds exactly Stage II's weight bytes to the plan (it runs on
/// the shared buffers), in every precision; `run` checks plan == carved.
#[test]
fn the_plan_counts_the_teachers_weights_and_nothing_more() {
    use semradiff_runtime::ptv3::Precision;
    let cfg = ModelConfig::preset("tiny").unwrap();
    let t = cfg.clone().with_teacher();
    for precision in [Precision::F32, Precision::F16, Precision::Int8] {
        let lim = ModelLimits { precision, ..limits(&cfg) };
        let a = Pipeline::plan_breakdown(&cfg, &lim).unwrap();
        let b = Pipeline::plan_breakdown(&t, &lim).unwrap();
        assert_eq!(a.model.teacher.total(), 0);
        assert_eq!(b.model.teacher.weights, b.model.stage2.weights, "{precision:?}");
        assert_eq!(b.model.teacher.total(), b.model.teacher.weights, "weights only");
        assert_eq!(b.total(), a.total() + b.model.stage2.weights);
        assert_eq!(b.model.weights(), a.model.weights() + b.model.stage2.weights);
        assert_eq!((b.model.stage1, b.model.stage2), (a.model.stage1, a.model.stage2));
    }
}
