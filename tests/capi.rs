//! The C ABI from C and C++: the generated header is current; the examples, built with the
//! system compilers against the shared and the static library (and through pkg-config and
//! CMake from an installed prefix), predict what `powerbev predict --rig` predicts on the same
//! pixels, cell for cell; the contract's bad arguments and threading, tried from C; the C
//! example clean under valgrind.

mod common;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

fn root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// target/<profile>: where cargo leaves the binary, libpowerbev.so and libpowerbev.a. `cargo
/// test` builds only the rlib, so the C libraries are built here once (a no-op when current).
fn lib_dir() -> PathBuf {
    static BUILT: OnceLock<PathBuf> = OnceLock::new();
    BUILT
        .get_or_init(|| {
            let d = Path::new(env!("CARGO_BIN_EXE_powerbev"))
                .parent()
                .unwrap()
                .to_path_buf();
            let profile = d.file_name().unwrap().to_string_lossy().into_owned();
            let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
            let mut cmd = Command::new(cargo);
            cmd.current_dir(root()).args(["build", "--lib", "--quiet"]);
            if profile == "release" {
                cmd.arg("--release");
            }
            run(&mut cmd);
            for f in ["libpowerbev.so", "libpowerbev.a"] {
                assert!(d.join(f).exists(), "{} missing", d.join(f).display());
            }
            d
        })
        .clone()
}

fn run(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap_or_else(|e| panic!("{cmd:?}: {e}"));
    assert!(
        out.status.success(),
        "{cmd:?} failed ({}):\n{}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

struct Fixture {
    dir: common::TempDir,
    weights: PathBuf,
    raw: PathBuf,
    /// `predict --rig`'s instance ids, (frames, x, y).
    reference: Vec<i32>,
    frames: usize,
}

/// Tiny random weights, the fixture rig exported raw, and `predict --rig` on it.
fn fixture() -> &'static Fixture {
    static F: OnceLock<Fixture> = OnceLock::new();
    F.get_or_init(|| {
        let dir = common::tmpdir("capi");
        let bin = env!("CARGO_BIN_EXE_powerbev");
        let weights = dir.join("tiny.safetensors");
        run(Command::new(bin)
            .args(["init-weights", "--config"])
            .arg(root().join("fixtures/tiny_config.json"))
            .arg("--out")
            .arg(&weights));
        let raw = dir.join("raw");
        let rig = root().join("fixtures/rig.json");
        run(Command::new(bin)
            .arg("export-raw")
            .arg("--rig")
            .arg(&rig)
            .arg("--out")
            .arg(&raw));
        let pred = dir.join("pred");
        run(Command::new(bin)
            .args(["predict", "--quiet", "--weights"])
            .arg(&weights)
            .arg("--rig")
            .arg(&rig)
            .arg("--out")
            .arg(&pred));
        let f = powerbev::tensors::TensorFile::read(&pred.join("prediction.safetensors")).unwrap();
        let t = f.get("instance").unwrap();
        let frames = t.dim(1).unwrap();
        let inst: Vec<i64> = t.flatten_all().unwrap().to_vec1().unwrap();
        let reference = inst.iter().map(|&v| v as i32).collect();
        Fixture {
            dir,
            weights,
            raw,
            reference,
            frames,
        }
    })
}

fn compile(compiler: &str, sources: &[PathBuf], out: &Path, extra: &[&str]) -> PathBuf {
    let mut cmd = Command::new(compiler);
    cmd.arg("-O1")
        .arg("-g")
        .arg("-Wall")
        .arg("-Werror")
        .arg("-I")
        .arg(root().join("include"))
        .arg("-I")
        .arg(root().join("examples/c"))
        .args(sources)
        .arg("-o")
        .arg(out)
        .args(extra);
    run(&mut cmd);
    out.to_path_buf()
}

fn refs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

fn shared_link(lib: &Path) -> Vec<String> {
    vec![
        format!("-L{}", lib.display()),
        "-lpowerbev".into(),
        format!("-Wl,-rpath,{}", lib.display()),
        "-lm".into(),
        "-pthread".into(),
    ]
}

fn static_link(lib: &Path) -> Vec<String> {
    vec![
        lib.join("libpowerbev.a").display().to_string(),
        "-lgcc_s".into(),
        "-lutil".into(),
        "-lrt".into(),
        "-lpthread".into(),
        "-lm".into(),
        "-ldl".into(),
    ]
}

/// Runs an example with --dump; checks its ids equal `predict --rig`'s, returns its stdout.
fn check_example(exe: &Path, tag: &str) -> String {
    let fx = fixture();
    let dump = fx.dir.join(format!("{tag}.bin"));
    let out = run(Command::new(exe)
        .arg(&fx.weights)
        .arg(&fx.raw)
        .arg("--dump")
        .arg(&dump));
    let bytes = std::fs::read(&dump).unwrap();
    let ids: Vec<i32> = bytes
        .chunks_exact(4)
        .map(|c| i32::from_ne_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert_eq!(ids.len(), fx.reference.len(), "{tag}: cell count");
    let differ = ids
        .iter()
        .zip(&fx.reference)
        .filter(|(a, b)| a != b)
        .count();
    assert_eq!(differ, 0, "{tag}: {differ} cells differ from predict --rig");
    let n_ref = {
        let hw = fx.reference.len() / fx.frames;
        let mut at_t0: Vec<i32> = fx.reference[hw..2 * hw]
            .iter()
            .copied()
            .filter(|&v| v > 0)
            .collect();
        at_t0.sort_unstable();
        at_t0.dedup();
        at_t0.len()
    };
    assert!(
        out.contains(&format!("frame 2: {n_ref} instances")),
        "{tag}: instance count not printed as expected ({n_ref}):\n{out}"
    );
    out
}

#[test]
fn header_is_current() {
    let cfg = cbindgen::Config::from_file(root().join("cbindgen.toml")).unwrap();
    let mut generated = Vec::new();
    cbindgen::Builder::new()
        .with_crate(root())
        .with_config(cfg)
        .generate()
        .expect("cbindgen")
        .write(&mut generated);
    let path = root().join("include/powerbev.h");
    if std::env::var_os("POWERBEV_WRITE_HEADER").is_some() {
        std::fs::write(&path, &generated).unwrap();
    }
    let current = std::fs::read(&path).unwrap_or_default();
    assert!(
        current == generated,
        "include/powerbev.h is stale: run scripts/gen-header.sh"
    );
    let text = String::from_utf8(generated).unwrap();
    for name in [
        "typedef struct PowerbevEngine PowerbevEngine;",
        "int powerbev_stream_push(",
        "const char *powerbev_last_error(void);",
        "double ego_to_world[16];",
    ] {
        assert!(text.contains(name), "header lacks {name}");
    }
}

#[test]
fn c_and_cpp_examples_equal_predict_rig_shared_and_static() {
    let fx = fixture();
    let lib = lib_dir();
    let c = [root().join("examples/c/stream.c")];
    let shared: Vec<String> = shared_link(&lib);
    let stat: Vec<String> = static_link(&lib);
    let exe = compile("cc", &c, &fx.dir.join("stream_c"), &refs(&shared));
    let out = check_example(&exe, "c-shared");
    eprintln!("{out}");
    let exe = compile("cc", &c, &fx.dir.join("stream_c_static"), &refs(&stat));
    check_example(&exe, "c-static");
    let mut cpp_args = vec!["-std=c++17"];
    cpp_args.extend(refs(&shared));
    let exe = compile(
        "c++",
        &[root().join("examples/cpp/stream.cpp")],
        &fx.dir.join("stream_cpp"),
        &cpp_args,
    );
    let cpp_out = check_example(&exe, "cpp-shared");
    assert_eq!(
        out, cpp_out,
        "the C and C++ examples print different results"
    );
}

#[test]
fn every_bad_argument_and_two_threads_from_c() {
    let fx = fixture();
    let lib = lib_dir();
    let mut args = shared_link(&lib);
    args.push("-pthread".into());
    let exe = compile(
        "cc",
        &[root().join("tests/c/abi_checks.c")],
        &fx.dir.join("abi_checks"),
        &refs(&args),
    );
    let out = run(Command::new(&exe).arg(&fx.weights).arg(&fx.raw));
    eprintln!("{out}");
    assert!(out.contains("0 failures"), "{out}");
    // Each case names what it checks; a sample of them must be there.
    for case in [
        "ok NULL weights path",
        "ok misaligned frame",
        "ok stride below 3 * width",
        "ok NaN ego pose",
        "ok unknown precision",
        "ok open bf16",
        "ok threaded result equals the single-threaded one",
    ] {
        assert!(out.contains(case), "missing: {case}\n{out}");
    }
    // With the portable bf16 kernel asked for (AMX off): bf16 runs on any CPU, and says so.
    let out = run(Command::new(&exe)
        .arg(&fx.weights)
        .arg(&fx.raw)
        .env("POWERBEV_DISABLE_AMX", "1")
        .env("POWERBEV_BF16_PORTABLE", "1"));
    assert!(out.contains("0 failures"), "{out}");
    assert!(out.contains("ok the portable bf16 kernel"), "{out}");
}

#[test]
fn c_example_is_clean_under_valgrind() {
    let fx = fixture();
    let lib = lib_dir();
    let exe = compile(
        "cc",
        &[root().join("examples/c/stream.c")],
        &fx.dir.join("stream_c_vg"),
        &refs(&shared_link(&lib)),
    );
    let out = Command::new("valgrind")
        .args([
            "--error-exitcode=99",
            "--leak-check=full",
            "--errors-for-leak-kinds=definite",
            "--show-leak-kinds=definite",
        ])
        .arg(&exe)
        .arg(&fx.weights)
        .arg(&fx.raw)
        .env("RAYON_NUM_THREADS", "2")
        .output()
        .expect("valgrind (a Debian package) must be installed");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "valgrind reported errors ({}):\n{stderr}",
        out.status
    );
    assert!(stderr.contains("ERROR SUMMARY: 0 errors"), "{stderr}");
    assert!(
        String::from_utf8_lossy(&out.stdout).contains("frame 2:"),
        "no prediction under valgrind"
    );
}

#[test]
fn installed_prefix_links_through_pkg_config_and_cmake() {
    let fx = fixture();
    let lib = lib_dir();
    let prefix = fx.dir.join("prefix");
    run(Command::new(root().join("scripts/install-capi.sh"))
        .arg(&prefix)
        .env("POWERBEV_NO_BUILD", "1")
        .env("POWERBEV_TARGET_DIR", &lib));
    // pkg-config
    let pc = run(Command::new("pkg-config")
        .args(["--cflags", "--libs", "powerbev"])
        .env("PKG_CONFIG_PATH", prefix.join("lib/pkgconfig")));
    let mut args: Vec<String> = pc.split_whitespace().map(String::from).collect();
    args.push(format!("-Wl,-rpath,{}", prefix.join("lib").display()));
    args.push("-lm".into());
    let exe = compile(
        "cc",
        &[root().join("examples/c/stream.c")],
        &fx.dir.join("stream_pc"),
        &refs(&args),
    );
    check_example(&exe, "pkg-config");
    // CMake: find_package(powerbev) and the shared, static and C++ targets.
    let build = fx.dir.join("cmake-build");
    run(Command::new("cmake")
        .arg("-S")
        .arg(root().join("examples"))
        .arg("-B")
        .arg(&build)
        .arg(format!("-DCMAKE_PREFIX_PATH={}", prefix.display()))
        .arg("-DCMAKE_BUILD_TYPE=Release"));
    run(Command::new("cmake").arg("--build").arg(&build));
    for exe in ["stream_c", "stream_c_static", "stream_cpp"] {
        check_example(&build.join(exe), &format!("cmake-{exe}"));
    }
}
