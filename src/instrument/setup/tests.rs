//! Unit tests of the setup file: parsing, validation, error messages and the documented example.

use super::*;

/// The example of `docs/conventions.md`, verbatim.
const EXAMPLE: &str = r#"{
  "schema": "ckm-setup/1",
  "pixel_size_nm": 162.5,
  "camera": { "offset_adu": 100.0, "sensitivity_e_per_adu": 0.5, "quantum_efficiency": 0.8,
              "read_noise_e": 1.5 },
  "optics": { "numerical_aperture": 0.5, "immersion_index": 1.0, "wavelength_nm": 532.0,
              "cubic_alpha_waves": 3.0, "cubic_angle_deg": 0.0 },
  "channels": [
    { "name": "minus", "region": "left",  "focus_offset_nm": -3850.0 },
    { "name": "plus",  "region": "right", "focus_offset_nm":  3850.0 }
  ]
}"#;

/// The example as a JSON value, for targeted edits.
fn example_value() -> serde_json::Value {
    serde_json::from_str(EXAMPLE).unwrap()
}

/// Parse an edited example and return the error message (panics if it parses).
fn err_of(v: &serde_json::Value) -> (SetupError, String) {
    let text = serde_json::to_string_pretty(v).unwrap();
    match Setup::from_json_str(&text) {
        Ok(s) => panic!("accepted an invalid setup: {s:?}"),
        Err(e) => {
            let msg = e.to_string();
            (e, msg)
        }
    }
}

/// Assert the message names `key` as `setup.json: key: ...` and contains `words`.
fn assert_names(msg: &str, key: &str, words: &str) {
    assert!(
        msg.starts_with(&format!("setup.json: {key}: ")),
        "message {msg:?} does not name key {key:?}"
    );
    assert!(
        msg.contains(words),
        "message {msg:?} does not say {words:?}"
    );
}

/// Set `v[path...] = new` (object keys and array indices as strings).
fn set(v: &mut serde_json::Value, path: &[&str], new: serde_json::Value) {
    let mut cur = v;
    for p in path {
        cur = match p.parse::<usize>() {
            Ok(i) => &mut cur[i],
            Err(_) => &mut cur[*p],
        };
    }
    *cur = new;
}

fn remove(v: &mut serde_json::Value, path: &[&str], key: &str) {
    let mut cur = v;
    for p in path {
        cur = match p.parse::<usize>() {
            Ok(i) => &mut cur[i],
            Err(_) => &mut cur[*p],
        };
    }
    cur.as_object_mut().unwrap().remove(key);
}

fn invalid_with(path: &[&str], new: serde_json::Value, key: &str, words: &str) {
    let mut v = example_value();
    set(&mut v, path, new);
    let (e, msg) = err_of(&v);
    assert_names(&msg, key, words);
    assert_eq!(e.key(), Some(key));
}

#[test]
fn example_parses_to_demo_and_round_trips() {
    let s = Setup::from_json_str(EXAMPLE).unwrap();
    assert_eq!(s, Setup::demo());
    let text = s.to_json_pretty();
    let back = Setup::from_json_str(&text).unwrap();
    assert_eq!(back, s);
    // Same JSON document (as values), i.e. no extra or missing keys on output.
    let a: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(a, example_value());
    assert_eq!(s.optics.cubic_angle_rad(), 0.0);
    assert_eq!(s.reference_channel().name, "minus");
}

#[test]
fn rect_regions_and_optional_keys_round_trip() {
    let mut v = example_value();
    set(
        &mut v,
        &["channels", "0", "region"],
        serde_json::json!({"x": 0, "y": 0, "width": 100, "height": 80}),
    );
    set(
        &mut v,
        &["channels", "1", "region"],
        serde_json::json!({"x": 120, "y": 4, "width": 100, "height": 80}),
    );
    set(&mut v, &["camera", "variance_map"], "var.tif".into());
    set(&mut v, &["camera", "offset_map"], "off.tif".into());
    set(&mut v, &["camera", "em_excess_noise"], 2.0.into());
    set(
        &mut v,
        &["optics", "spherical_aberration_nm"],
        (-50.0).into(),
    );
    let s = Setup::from_json_str(&v.to_string()).unwrap();
    assert_eq!(s.optics.spherical_aberration_nm, -50.0);
    assert!((s.optics.spherical_aberration_waves() + 50.0 / 532.0).abs() < 1e-15);
    assert_eq!(
        s.channels[1].region,
        RegionSpec::Rect(Rect {
            x: 120,
            y: 4,
            width: 100,
            height: 80
        })
    );
    assert_eq!(s.camera.em_excess_noise, Some(2.0));
    let out: serde_json::Value = serde_json::from_str(&s.to_json_pretty()).unwrap();
    assert_eq!(out, v);
    assert_eq!(
        s.channel_rects(300, 100).unwrap(),
        [
            Rect {
                x: 0,
                y: 0,
                width: 100,
                height: 80
            },
            Rect {
                x: 120,
                y: 4,
                width: 100,
                height: 80
            }
        ]
    );
}

#[test]
fn defaults_for_optional_keys() {
    let mut v = example_value();
    remove(&mut v, &["camera"], "quantum_efficiency");
    remove(&mut v, &["camera"], "read_noise_e");
    remove(&mut v, &["optics"], "cubic_angle_deg");
    let s = Setup::from_json_str(&v.to_string()).unwrap();
    assert_eq!(s.camera.quantum_efficiency, 1.0);
    assert_eq!(s.camera.read_noise_e, 0.0);
    assert_eq!(s.camera.variance_map, None);
    assert_eq!(s.camera.offset_map, None);
    assert_eq!(s.camera.em_excess_noise, None);
    assert_eq!(s.optics.cubic_angle_deg, 0.0);
    assert_eq!(s.optics.spherical_aberration_nm, 0.0);
    // Written back without the key (old readers of the file see the document they know).
    assert!(!s.to_json_pretty().contains("spherical"));
}

#[test]
fn missing_required_keys_are_named() {
    for (path, key, full) in [
        (&[][..], "pixel_size_nm", "pixel_size_nm"),
        (&["camera"][..], "offset_adu", "camera.offset_adu"),
        (
            &["camera"][..],
            "sensitivity_e_per_adu",
            "camera.sensitivity_e_per_adu",
        ),
        (
            &["optics"][..],
            "numerical_aperture",
            "optics.numerical_aperture",
        ),
        (&["optics"][..], "immersion_index", "optics.immersion_index"),
        (&["optics"][..], "wavelength_nm", "optics.wavelength_nm"),
        (
            &["optics"][..],
            "cubic_alpha_waves",
            "optics.cubic_alpha_waves",
        ),
        (&["channels", "1"][..], "region", "channels[1].region"),
        (
            &["channels", "0"][..],
            "focus_offset_nm",
            "channels[0].focus_offset_nm",
        ),
        (&["channels", "1"][..], "name", "channels[1].name"),
        (&[][..], "camera", "camera"),
    ] {
        let mut v = example_value();
        remove(&mut v, path, key);
        let (e, msg) = err_of(&v);
        assert!(matches!(e, SetupError::Parse { .. }), "{msg}");
        assert_names(&msg, full, "missing");
    }
}

#[test]
fn missing_or_wrong_schema_is_reported_first() {
    let mut v = example_value();
    remove(&mut v, &[], "schema");
    let (_, msg) = err_of(&v);
    assert_names(&msg, "schema", "missing");
    // Even with other problems (a future schema with new keys), the schema is the message.
    let mut v = example_value();
    set(&mut v, &["schema"], "ckm-setup/2".into());
    set(&mut v, &["camera", "new_key"], 1.0.into());
    let (_, msg) = err_of(&v);
    assert_names(
        &msg,
        "schema",
        "must be \"ckm-setup/1\", got \"ckm-setup/2\"",
    );
    invalid_with(
        &["schema"],
        "ckm-setup".into(),
        "schema",
        "must be \"ckm-setup/1\"",
    );
}

#[test]
fn unknown_keys_are_named() {
    for (path, full) in [
        (&["camera", "ofset_adu"][..], "camera.ofset_adu"),
        (&["optics", "na"][..], "optics.na"),
        (
            &["optics", "spherical_aberation_nm"][..],
            "optics.spherical_aberation_nm",
        ),
        (&["extra"][..], "extra"),
        (&["channels", "1", "focus"][..], "channels[1].focus"),
    ] {
        let mut v = example_value();
        set(&mut v, path, 1.0.into());
        let (_, msg) = err_of(&v);
        assert_names(&msg, full, "unknown key");
    }
    // Unknown key inside an explicit rectangle region.
    let mut v = example_value();
    set(
        &mut v,
        &["channels", "1", "region"],
        serde_json::json!({"x": 0, "y": 0, "width": 1, "height": 1, "w": 3}),
    );
    let (_, msg) = err_of(&v);
    assert_names(&msg, "channels[1].region.w", "unknown key");
}

#[test]
fn wrong_types_are_named() {
    for (path, new, full) in [
        (
            &["camera", "offset_adu"][..],
            serde_json::json!("100"),
            "camera.offset_adu",
        ),
        (
            &["pixel_size_nm"][..],
            serde_json::json!(null),
            "pixel_size_nm",
        ),
        (
            &["optics"][..],
            serde_json::json!([0.5, 1.0, 532.0, 3.0, 0.0]),
            "optics",
        ),
        (&["camera"][..], serde_json::json!([100.0, 0.5]), "camera"),
        (&["camera"][..], serde_json::json!(7), "camera"),
        (
            &["optics", "spherical_aberration_nm"][..],
            serde_json::json!("50 nm"),
            "optics.spherical_aberration_nm",
        ),
        (
            &["channels", "1"][..],
            serde_json::json!(["plus", "right", 3850.0]),
            "channels[1]",
        ),
        (&["channels"][..], serde_json::json!({}), "channels"),
        (
            &["channels", "0", "name"][..],
            serde_json::json!(3),
            "channels[0].name",
        ),
        (
            &["channels", "1", "region"][..],
            serde_json::json!(5),
            "channels[1].region",
        ),
        (
            &["channels", "1", "region"][..],
            serde_json::json!({"x": 0.5, "y": 0, "width": 1, "height": 1}),
            "channels[1].region.x",
        ),
    ] {
        let mut v = example_value();
        set(&mut v, path, new);
        let (e, msg) = err_of(&v);
        assert!(matches!(e, SetupError::Parse { .. }), "{msg}");
        assert_names(&msg, full, "wrong type");
    }
}

#[test]
fn bad_region_strings_and_negative_sizes_are_named() {
    invalid_with_parse(
        &["channels", "1", "region"],
        "rigth".into(),
        "channels[1].region",
        "\"rigth\"",
    );
    invalid_with_parse(
        &["channels", "0", "region"],
        serde_json::json!({"x": -1, "y": 0, "width": 1, "height": 1}),
        "channels[0].region.x",
        "invalid value",
    );
}

fn invalid_with_parse(path: &[&str], new: serde_json::Value, key: &str, words: &str) {
    let mut v = example_value();
    set(&mut v, path, new);
    let (e, msg) = err_of(&v);
    assert!(matches!(e, SetupError::Parse { .. }), "{msg}");
    assert_names(&msg, key, words);
}

#[test]
fn syntax_errors_and_duplicates() {
    let e = Setup::from_json_str("{\"schema\": \"ckm-setup/1\",").unwrap_err();
    assert!(e.to_string().contains("invalid JSON"), "{e}");
    let e = Setup::from_json_str(&format!("{EXAMPLE} x")).unwrap_err();
    assert!(e.to_string().contains("trailing"), "{e}");
    let dup = EXAMPLE.replace(
        "\"pixel_size_nm\": 162.5,",
        "\"pixel_size_nm\": 162.5, \"pixel_size_nm\": 100.0,",
    );
    let msg = Setup::from_json_str(&dup).unwrap_err().to_string();
    assert_names(&msg, "pixel_size_nm", "duplicate key");
    let msg = Setup::from_json_str("[]").unwrap_err().to_string();
    assert!(msg.contains("wrong type"), "{msg}");
}

#[test]
fn out_of_range_values_are_named() {
    use serde_json::json;
    let cases: Vec<(&[&str], serde_json::Value, &str, &str)> = vec![
        (&["pixel_size_nm"], json!(0.0), "pixel_size_nm", "> 0"),
        (&["pixel_size_nm"], json!(-5.0), "pixel_size_nm", "> 0"),
        (
            &["camera", "offset_adu"],
            json!(-1.0),
            "camera.offset_adu",
            "[0, 65535]",
        ),
        (
            &["camera", "sensitivity_e_per_adu"],
            json!(0.0),
            "camera.sensitivity_e_per_adu",
            "> 0",
        ),
        (
            &["camera", "quantum_efficiency"],
            json!(0.0),
            "camera.quantum_efficiency",
            "(0, 1]",
        ),
        (
            &["camera", "quantum_efficiency"],
            json!(1.2),
            "camera.quantum_efficiency",
            "(0, 1]",
        ),
        (
            &["camera", "read_noise_e"],
            json!(-0.1),
            "camera.read_noise_e",
            "≥ 0",
        ),
        (
            &["camera", "em_excess_noise"],
            json!(2.5),
            "camera.em_excess_noise",
            "[1, 2]",
        ),
        (
            &["camera", "em_excess_noise"],
            json!(0.9),
            "camera.em_excess_noise",
            "[1, 2]",
        ),
        (
            &["camera", "variance_map"],
            json!(""),
            "camera.variance_map",
            "non-empty",
        ),
        (
            &["optics", "numerical_aperture"],
            json!(0.0),
            "optics.numerical_aperture",
            "> 0",
        ),
        (
            &["optics", "numerical_aperture"],
            json!(1.2),
            "optics.numerical_aperture",
            "must be smaller than optics.immersion_index (1), got 1.2",
        ),
        (
            &["optics", "immersion_index"],
            json!(0.9),
            "optics.immersion_index",
            "≥ 1",
        ),
        (
            &["optics", "wavelength_nm"],
            json!(0.0),
            "optics.wavelength_nm",
            "> 0",
        ),
        (
            &["optics", "wavelength_nm"],
            json!(-532.0),
            "optics.wavelength_nm",
            "> 0",
        ),
        (
            &["optics", "cubic_alpha_waves"],
            json!(-3.0),
            "optics.cubic_alpha_waves",
            "≥ 0",
        ),
        (
            &["optics", "spherical_aberration_nm"],
            json!(532.5),
            "optics.spherical_aberration_nm",
            "|value| ≤ optics.wavelength_nm (532), got 532.5",
        ),
        (
            &["optics", "spherical_aberration_nm"],
            json!(-600.0),
            "optics.spherical_aberration_nm",
            "6ρ⁴ − 6ρ² + 1",
        ),
        (
            &["channels", "1", "name"],
            json!("minus"),
            "channels[1].name",
            "duplicate channel name",
        ),
        (
            &["channels", "0", "name"],
            json!("  "),
            "channels[0].name",
            "non-empty",
        ),
        (
            &["channels", "1", "focus_offset_nm"],
            json!(-3850.0),
            "channels[1].focus_offset_nm",
            "must differ",
        ),
        (
            &["channels", "1", "region"],
            json!("left"),
            "channels[1].region",
            "overlaps",
        ),
        (
            &["channels", "1", "region"],
            json!("top"),
            "channels[1].region",
            "does not pair",
        ),
    ];
    for (path, new, key, words) in cases {
        invalid_with(path, new, key, words);
    }
    // Exact Display form promised in the docs.
    let mut v = example_value();
    set(&mut v, &["optics", "numerical_aperture"], json!(1.2));
    let (_, msg) = err_of(&v);
    assert_eq!(
            msg,
            "setup.json: optics.numerical_aperture: must be smaller than optics.immersion_index (1), got 1.2"
        );
}

#[test]
fn non_finite_values_are_named() {
    // JSON cannot spell NaN/inf; these reach validate() from code (or 1e400 overflows in JSON).
    let msg = Setup::from_json_str(&EXAMPLE.replace("162.5", "1e400"))
        .unwrap_err()
        .to_string();
    assert_names(&msg, "pixel_size_nm", "out of range");
    type Edit = fn(&mut Setup);
    let checks: Vec<(Edit, &str)> = vec![
        (|s| s.pixel_size_nm = f64::NAN, "pixel_size_nm"),
        (|s| s.camera.offset_adu = f64::NAN, "camera.offset_adu"),
        (
            |s| s.camera.sensitivity_e_per_adu = f64::INFINITY,
            "camera.sensitivity_e_per_adu",
        ),
        (
            |s| s.camera.quantum_efficiency = f64::NAN,
            "camera.quantum_efficiency",
        ),
        (
            |s| s.camera.read_noise_e = f64::INFINITY,
            "camera.read_noise_e",
        ),
        (
            |s| s.camera.em_excess_noise = Some(f64::NAN),
            "camera.em_excess_noise",
        ),
        (
            |s| s.optics.numerical_aperture = f64::NAN,
            "optics.numerical_aperture",
        ),
        (
            |s| s.optics.immersion_index = f64::INFINITY,
            "optics.immersion_index",
        ),
        (
            |s| s.optics.wavelength_nm = f64::NAN,
            "optics.wavelength_nm",
        ),
        (
            |s| s.optics.cubic_alpha_waves = f64::INFINITY,
            "optics.cubic_alpha_waves",
        ),
        (
            |s| s.optics.cubic_angle_deg = f64::NAN,
            "optics.cubic_angle_deg",
        ),
        (
            |s| s.optics.spherical_aberration_nm = f64::NAN,
            "optics.spherical_aberration_nm",
        ),
        (
            |s| s.channels[0].focus_offset_nm = f64::NAN,
            "channels[0].focus_offset_nm",
        ),
    ];
    for (edit, key) in checks {
        let mut s = Setup::demo();
        edit(&mut s);
        let e = s.validate().unwrap_err();
        assert_eq!(e.key(), Some(key), "{e}");
        assert_names(&e.to_string(), key, "must be");
    }
}

#[test]
fn channel_count_must_be_two() {
    let mut v = example_value();
    let extra = v["channels"][1].clone();
    v["channels"].as_array_mut().unwrap().push(extra);
    let (_, msg) = err_of(&v);
    assert_names(&msg, "channels", "exactly 2 channels (biplane pair), got 3");
    v["channels"].as_array_mut().unwrap().truncate(1);
    let (_, msg) = err_of(&v);
    assert_names(&msg, "channels", "exactly 2 channels (biplane pair), got 1");
}

#[test]
fn static_rect_checks() {
    use serde_json::json;
    let mut v = example_value();
    set(
        &mut v,
        &["channels", "0", "region"],
        json!({"x": 0, "y": 0, "width": 10, "height": 10}),
    );
    set(
        &mut v,
        &["channels", "1", "region"],
        json!({"x": 5, "y": 5, "width": 10, "height": 10}),
    );
    let (_, msg) = err_of(&v);
    assert_names(&msg, "channels[1].region", "overlaps");
    set(
        &mut v,
        &["channels", "1", "region"],
        json!({"x": 20, "y": 0, "width": 10, "height": 9}),
    );
    let (_, msg) = err_of(&v);
    assert_names(&msg, "channels[1].region", "same size");
    set(
        &mut v,
        &["channels", "1", "region"],
        json!({"x": 20, "y": 0, "width": 0, "height": 10}),
    );
    let (_, msg) = err_of(&v);
    assert_names(&msg, "channels[1].region", "width and height > 0");
    let big = usize::MAX;
    set(
        &mut v,
        &["channels", "1", "region"],
        json!({"x": big, "y": 0, "width": 10, "height": 10}),
    );
    let (_, msg) = err_of(&v);
    assert_names(&msg, "channels[1].region", "too large");
}

#[test]
fn channel_rects_resolve_halves() {
    let s = Setup::demo();
    assert_eq!(
        s.channel_rects(512, 256).unwrap(),
        [
            Rect {
                x: 0,
                y: 0,
                width: 256,
                height: 256
            },
            Rect {
                x: 256,
                y: 0,
                width: 256,
                height: 256
            }
        ]
    );
    let mut tb = s.clone();
    tb.channels[0].region = RegionSpec::Bottom;
    tb.channels[1].region = RegionSpec::Top;
    assert_eq!(
        tb.channel_rects(100, 60).unwrap(),
        [
            Rect {
                x: 0,
                y: 30,
                width: 100,
                height: 30
            },
            Rect {
                x: 0,
                y: 0,
                width: 100,
                height: 30
            }
        ]
    );
    // Odd split dimension.
    let msg = s.channel_rects(513, 256).unwrap_err().to_string();
    assert_names(&msg, "channels[0].region", "even");
    let msg = tb.channel_rects(100, 61).unwrap_err().to_string();
    assert_names(&msg, "channels[0].region", "even");
    // Odd height is fine for a left/right split.
    assert!(s.channel_rects(512, 255).is_ok());
    let msg = s.channel_rects(0, 10).unwrap_err().to_string();
    assert_names(&msg, "channels[0].region", "even");
}

#[test]
fn channel_rects_reject_misfit_size_and_overlap() {
    let mut s = Setup::demo();
    // Rect + half: different size.
    s.channels[0].region = RegionSpec::Rect(Rect {
        x: 0,
        y: 0,
        width: 200,
        height: 256,
    });
    let msg = s.channel_rects(512, 256).unwrap_err().to_string();
    assert_names(&msg, "channels[1].region", "same size");
    // Rect + half: same size but overlapping.
    s.channels[0].region = RegionSpec::Rect(Rect {
        x: 200,
        y: 0,
        width: 256,
        height: 256,
    });
    let msg = s.channel_rects(512, 256).unwrap_err().to_string();
    assert_names(&msg, "channels[1].region", "overlaps");
    // Rect that does not fit in the frame.
    s.channels[0].region = RegionSpec::Rect(Rect {
        x: 0,
        y: 10,
        width: 256,
        height: 256,
    });
    let msg = s.channel_rects(512, 256).unwrap_err().to_string();
    assert_names(&msg, "channels[0].region", "does not fit");
    // Fine when it fits.
    s.channels[0].region = RegionSpec::Rect(Rect {
        x: 0,
        y: 0,
        width: 256,
        height: 256,
    });
    assert!(s.channel_rects(512, 256).is_ok());
}

#[test]
fn load_resolves_relative_map_paths_and_labels_errors() {
    let dir = tempfile::tempdir().unwrap();
    let mut v = example_value();
    set(&mut v, &["camera", "variance_map"], "maps/var.tif".into());
    set(&mut v, &["camera", "offset_map"], "/abs/off.tif".into());
    let path = dir.path().join("scope.json");
    std::fs::write(&path, v.to_string()).unwrap();
    let s = Setup::load(&path).unwrap();
    assert_eq!(s.camera.variance_map, Some(dir.path().join("maps/var.tif")));
    assert_eq!(s.camera.offset_map, Some(PathBuf::from("/abs/off.tif")));

    set(&mut v, &["pixel_size_nm"], (-1.0).into());
    std::fs::write(&path, v.to_string()).unwrap();
    let msg = Setup::load(&path).unwrap_err().to_string();
    assert!(
        msg.starts_with(&format!("{}: pixel_size_nm: ", path.display())),
        "{msg}"
    );
    let missing = dir.path().join("nope.json");
    let e = Setup::load(&missing).unwrap_err();
    assert!(matches!(e, SetupError::Io { .. }));
    assert!(e.to_string().contains("nope.json"), "{e}");
}
