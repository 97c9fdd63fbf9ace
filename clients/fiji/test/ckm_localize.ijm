// Headless test macro for "CKM Localize" (driven by clients/fiji/test/test_fiji.py).
// Argument: "server|calibration|movie.tif|out.tsv|mode[|method]"; mode "image" sends the open stack, "file"
// the path; method (gaussian|spline-mle) is passed as the plugin's method option when given.
// Writes the Results table (headings, every value with 9 decimals) and the render's title/size to out.tsv.
args = split(getArgument(), "|");
server = args[0]; cal = args[1]; movie = args[2]; out = args[3]; mode = args[4];
opt = "";
if (args.length > 5) opt = " method=" + args[5];
setBatchMode(true);
if (mode == "file") {
    run("CKM Localize", "server=" + server + " calibration=" + cal + " file=[" + movie + "] render_pixel_nm=50" + opt);
    frames = -1;
} else {
    open(movie);
    frames = nSlices;
    run("CKM Localize", "server=" + server + " calibration=" + cal + " render_pixel_nm=50" + opt);
}
f = File.open(out);
print(f, "frames\t" + frames);
print(f, "images\t" + nImages);
print(f, "render\t" + getTitle() + "\t" + getWidth() + "\t" + getHeight() + "\t" + bitDepth());
headings = split(String.getResultsHeadings, "\t");
h = "";
for (k = 0; k < headings.length; k++) h = h + headings[k] + "\t";
print(f, "headings\t" + h);
print(f, "rows\t" + nResults);
for (i = 0; i < nResults; i++) {
    line = "";
    for (k = 0; k < headings.length; k++) {
        if (headings[k] != " ") line = line + d2s(getResult(headings[k], i), 9) + "\t";
    }
    print(f, "row\t" + line);
}
File.close(f);
print("CKM_FIJI_MACRO_DONE");
