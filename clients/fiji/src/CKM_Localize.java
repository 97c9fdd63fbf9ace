import ckm.CkmClient;
import ckm.CkmException;
import ij.IJ;
import ij.ImagePlus;
import ij.Macro;
import ij.Prefs;
import ij.WindowManager;
import ij.gui.GenericDialog;
import ij.io.FileSaver;
import ij.macro.Interpreter;
import ij.measure.ResultsTable;
import ij.plugin.PlugIn;
import java.awt.GraphicsEnvironment;
import java.awt.image.BufferedImage;
import java.io.ByteArrayInputStream;
import java.io.File;
import java.io.IOException;
import java.nio.charset.StandardCharsets;
import java.util.Locale;
import java.util.Map;
import javax.imageio.ImageIO;

/**
 * "CKM Localize" (Plugins › CKM): sends the current image stack (or a chosen TIFF file) to a CKM server,
 * localises it with a calibration, shows progress, puts the localisations into the Results table with
 * ThunderSTORM's column names ("frame" 1-based, "x [nm]", "y [nm]", "z [nm]", ...) and opens the
 * rendered image. Macro-recordable:
 * {@code run("CKM Localize", "server=http://127.0.0.1:8571 calibration=<id> render_pixel_nm=20");}
 * Keys: server, token, calibration, file (empty: the current image), method (gaussian|spline-mle, as
 * {@code ckm localize --method}), threshold_sigma, lateral (weighted|average|reference), z_relative_to_focus
 * (flag), render_pixel_nm (0: no render).
 */
public class CKM_Localize implements PlugIn {
    private static final String PREF = "ckm.";
    private static final String[] LATERAL = {"weighted", "average", "reference"};
    private static final String[] METHOD = {"gaussian", "spline-mle"};

    /** Parameters of one run. */
    static final class Params {
        String server;
        String token;
        String calibration;
        String file;
        String method;
        double thresholdSigma;
        String lateral;
        boolean zRelative;
        double renderPixelNm;
    }

    @Override
    public void run(String arg) {
        String options = Macro.getOptions();
        Params p = options != null ? fromMacro(options) : fromDialog();
        if (p == null) return;
        try {
            localize(p);
        } catch (IOException e) {
            fail(e instanceof CkmException ? e.getMessage() : "cannot reach the CKM server at " + p.server
                + ": " + e.getMessage());
        } catch (RuntimeException e) {
            fail(e.toString());
        }
    }

    private static void fail(String msg) {
        IJ.log("CKM Localize: error: " + msg);
        if (!GraphicsEnvironment.isHeadless()) IJ.error("CKM Localize", msg);
        if (Macro.getOptions() != null || Interpreter.isBatchMode()) Macro.abort();
    }

    /** Parameters from macro options (no dialog, so it also runs headless). */
    static Params fromMacro(String o) {
        Params p = new Params();
        p.server = Macro.getValue(o, "server", Prefs.get(PREF + "server", "http://127.0.0.1:8571"));
        p.token = Macro.getValue(o, "token", "");
        p.calibration = Macro.getValue(o, "calibration", "");
        p.file = Macro.getValue(o, "file", "");
        p.method = Macro.getValue(o, "method", "gaussian");
        // Default as the server's and ckm localize's: 6 sigma for gaussian, 5 for spline-mle.
        String thr = "spline-mle".equals(p.method) ? "5" : "6";
        p.thresholdSigma = number(Macro.getValue(o, "threshold_sigma", thr), "threshold_sigma");
        p.lateral = Macro.getValue(o, "lateral", "weighted");
        p.zRelative = (" " + o + " ").contains(" z_relative_to_focus ");
        p.renderPixelNm = number(Macro.getValue(o, "render_pixel_nm", "20"), "render_pixel_nm");
        return p;
    }

    private static double number(String s, String key) {
        try {
            return Double.parseDouble(s.trim());
        } catch (NumberFormatException e) {
            throw new IllegalArgumentException(key + " must be a number, got \"" + s + "\"");
        }
    }

    /** Parameters from a GenericDialog (its fields are recorded by the macro recorder). */
    static Params fromDialog() {
        String server = Prefs.get(PREF + "server", "http://127.0.0.1:8571");
        String cal = Prefs.get(PREF + "calibration", "");
        if (cal.isEmpty()) {
            try {
                String newest = new CkmClient(server, "").newestDoneCalibration();
                if (newest != null) cal = newest;
            } catch (IOException e) {
                // server not reachable yet: the user types it in
            }
        }
        GenericDialog gd = new GenericDialog("CKM Localize");
        gd.addStringField("Server", server, 30);
        gd.addStringField("Token", "", 30);
        gd.addStringField("Calibration", cal, 38);
        gd.addStringField("File", "", 30);
        gd.addMessage("(File empty: send the current image stack)");
        gd.addChoice("Method", METHOD, Prefs.get(PREF + "method", "gaussian"));
        gd.addNumericField("Threshold_sigma", Prefs.get(PREF + "threshold", 6.0), 1);
        gd.addChoice("Lateral", LATERAL, Prefs.get(PREF + "lateral", "weighted"));
        gd.addCheckbox("Z_relative_to_focus", false);
        gd.addNumericField("Render_pixel_nm", Prefs.get(PREF + "render", 20.0), 1, 6, "nm (0 = no render)");
        gd.showDialog();
        if (gd.wasCanceled()) return null;
        Params p = new Params();
        p.server = gd.getNextString();
        p.token = gd.getNextString();
        p.calibration = gd.getNextString().trim();
        p.file = gd.getNextString().trim();
        p.method = gd.getNextChoice();
        p.thresholdSigma = gd.getNextNumber();
        p.lateral = gd.getNextChoice();
        p.zRelative = gd.getNextBoolean();
        p.renderPixelNm = gd.getNextNumber();
        Prefs.set(PREF + "server", p.server);
        Prefs.set(PREF + "calibration", p.calibration);
        Prefs.set(PREF + "threshold", p.thresholdSigma);
        Prefs.set(PREF + "lateral", p.lateral);
        Prefs.set(PREF + "method", p.method);
        Prefs.set(PREF + "render", p.renderPixelNm);
        return p;
    }

    /** Submit, poll with progress, fill the Results table, open the render. */
    static void localize(Params p) throws IOException {
        if (p.calibration.isEmpty()) throw new IllegalArgumentException("no calibration id given");
        if (!(p.thresholdSigma > 0) || Double.isInfinite(p.thresholdSigma)) {
            throw new IllegalArgumentException("threshold_sigma must be finite and > 0");
        }
        if (!java.util.Arrays.asList(METHOD).contains(p.method)) {
            throw new IllegalArgumentException("method must be gaussian or spline-mle, got \"" + p.method + "\"");
        }
        CkmClient c = new CkmClient(p.server, p.token);
        Map<String, String> fields = CkmClient.fields(
            "calibration_id", p.calibration,
            "threshold_sigma", Double.toString(p.thresholdSigma),
            "lateral", p.lateral,
            "method", p.method,
            "z_relative_to_focus", p.zRelative ? "true" : "false");
        Map<String, Object> job;
        String source;
        if (!p.file.isEmpty()) {
            File f = new File(p.file);
            if (!f.isFile()) throw new IllegalArgumentException("no such file: " + p.file);
            source = f.getName();
            IJ.showStatus("CKM: uploading " + source);
            job = c.submitJob(fields, null, f);
        } else {
            ImagePlus imp = WindowManager.getCurrentImage();
            if (imp == null) throw new IllegalArgumentException("no image open (and no file given)");
            if (imp.getBitDepth() == 24) throw new IllegalArgumentException("CKM needs grey-scale frames, not RGB");
            source = imp.getTitle();
            IJ.showStatus("CKM: uploading " + source + " (" + imp.getStackSize() + " frames)");
            job = c.submitJob(fields, new FileSaver(imp).serialize(), null);
        }
        String id = String.valueOf(job.get("id"));
        Map<String, Object> st = waitJob(c, id);
        IJ.showStatus("CKM: fetching localisations");
        String csv = new String(c.getBytes("/v1/jobs/" + id + "/localizations?format=csv"), StandardCharsets.UTF_8);
        CkmClient.Table t = CkmClient.parseCsv(csv);
        ResultsTable rt = ResultsTable.getResultsTable();
        if (rt == null) rt = new ResultsTable();
        rt.reset();
        rt.setPrecision(3);
        for (double[] row : t.rows) {
            rt.incrementCounter();
            for (int k = 0; k < t.headers.length; k++) rt.addValue(t.headers[k], row[k]);
        }
        if (!GraphicsEnvironment.isHeadless()) rt.show("Results");
        IJ.log(String.format(Locale.ROOT, "CKM Localize: job %s: %d localisations from %s frames of %s (%s)",
            id, t.rows.size(), str(st.get("frames_done")), source, p.method));
        if (p.renderPixelNm > 0) {
            byte[] png = c.getBytes("/v1/jobs/" + id + "/render.png?pixel_nm="
                + CkmClient.enc(Double.toString(p.renderPixelNm)));
            BufferedImage bi = ImageIO.read(new ByteArrayInputStream(png));
            if (bi == null) throw new IOException("the render is not a readable PNG");
            ImagePlus r = new ImagePlus("CKM render " + id, bi);
            r.setProperty("Info", "ckm_job=" + id + "\npixel_nm=" + p.renderPixelNm + "\n");
            ij.measure.Calibration cal = r.getCalibration();
            cal.pixelWidth = p.renderPixelNm;
            cal.pixelHeight = p.renderPixelNm;
            cal.setUnit("nm");
            if (!GraphicsEnvironment.isHeadless() || Interpreter.isBatchMode()) r.show();
        }
        IJ.showProgress(1.0);
        IJ.showStatus("CKM: " + t.rows.size() + " localisations");
    }

    private static String str(Object o) {
        if (o instanceof Double && ((Double) o) == Math.rint((Double) o)) return Long.toString(((Double) o).longValue());
        return String.valueOf(o);
    }

    /** Poll the job until it ends; progress bar over frames. Throws CkmException if it failed. */
    static Map<String, Object> waitJob(CkmClient c, String id) throws IOException {
        while (true) {
            Map<String, Object> st = c.getJson("/v1/jobs/" + id);
            String state = String.valueOf(st.get("state"));
            double done = st.get("frames_done") instanceof Double ? (Double) st.get("frames_done") : 0;
            double total = st.get("frames_total") instanceof Double ? (Double) st.get("frames_total") : 0;
            if (total > 0) IJ.showProgress(done / total);
            IJ.showStatus("CKM: " + state + " " + str(st.get("frames_done")) + "/" + str(st.get("frames_total"))
                + " frames, " + str(st.get("localizations")) + " localisations");
            if ("done".equals(state)) return st;
            if ("failed".equals(state) || "cancelled".equals(state)) {
                throw new CkmException(0, "job " + state, "job " + id + " " + state + ": " + st.get("error"));
            }
            if (IJ.escapePressed()) {
                c.delete("/v1/jobs/" + id);
                throw new CkmException(0, "cancelled", "job " + id + " cancelled by the user (Esc)");
            }
            try {
                Thread.sleep(200);
            } catch (InterruptedException e) {
                Thread.currentThread().interrupt();
                throw new IOException("interrupted while waiting for job " + id);
            }
        }
    }
}
