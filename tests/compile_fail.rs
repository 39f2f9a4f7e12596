//! The `#[ocs::system]` macro rejects wrong model signatures with errors that point at the
//! offending item and say what is expected.

#[test]
fn macro_errors() {
    let t = trybuild::TestCases::new();
    t.compile_fail("tests/ui/*.rs");
}
